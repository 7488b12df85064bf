"""The robot interface and the 10 Hz control loop.

``Robot`` is a structural ``typing.Protocol``: any object with these four methods
is a robot, so a real UR5 driver (e.g. two RTDE connections + a head camera) can
be plugged in without dail_jax depending on it, and without subclassing anything.
The CPU MuJoCo stand-in is ``dail_jax.sim.standin_robot.StandInRobot``.

Like ``dail_jax.deploy.runtime`` this module imports only the standard library and
numpy, so the loop runs on a robot PC that has no training stack.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Protocol, runtime_checkable

import numpy as np
from tqdm import tqdm


@runtime_checkable
class Robot(Protocol):
    """What the loop needs from a dual-arm robot. Conventions: docs/ARCHITECTURE.md.

    Row 0 is the left arm, row 1 the right arm. All poses are in the WORLD frame
    (z up, metres; the left arm at +y), orientations as extrinsic XYZ Euler angles
    (R = Rz(g) Ry(b) Rx(a)), gripper angles in degrees (0 = closed, 60 = open).
    A driver converts to and from its controller's frames (e.g. UR base frames,
    rotation vectors) itself.
    """

    def read_image(self) -> np.ndarray:
        """Latest head_left RGB frame, uint8 (H, W, 3), resized to the policy's image size."""
        ...

    def read_arm_states(self) -> np.ndarray:
        """Measured arm states (2, 10): [x y z cos a sin a cos b sin b cos g sin g gripper_deg]."""
        ...

    def send_tcp_targets(self, pos: np.ndarray, euler: np.ndarray) -> None:
        """Absolute TCP targets, pos (2, 3) m and euler (2, 3) rad, to reach within one period."""
        ...

    def send_gripper(self, deg: np.ndarray) -> None:
        """Gripper commands (2,) deg; GRIPPER_CLOSE_CMD_DEG (5) when grasping, for grip force."""
        ...


@dataclasses.dataclass
class LoopStats:
    """Per-cycle timings (ms) of one run of ``run_loop``."""

    period_s: float
    realtime: bool
    cycle_ms: list = dataclasses.field(
        default_factory=list
    )  # read + act + send (the work of a cycle)
    act_ms: list = dataclasses.field(default_factory=list)  # Policy.act alone
    io_ms: list = dataclasses.field(default_factory=list)  # robot reads + sends
    jitter_ms: list = dataclasses.field(default_factory=list)  # cycle start - scheduled start
    missed: int = 0  # cycles whose work overran the period (the next deadline was missed)
    released_at: list = dataclasses.field(
        default_factory=list
    )  # steps where the release rule fired
    wall_s: float = 0.0

    @property
    def steps(self) -> int:
        return len(self.cycle_ms)

    def summary(self) -> dict:
        def s(v):
            a = np.asarray(v, np.float64)
            if a.size == 0:
                return {
                    "mean": float("nan"),
                    "p50": float("nan"),
                    "p99": float("nan"),
                    "max": float("nan"),
                }
            return {
                "mean": float(a.mean()),
                "p50": float(np.percentile(a, 50)),
                "p99": float(np.percentile(a, 99)),
                "max": float(a.max()),
            }

        return {
            "steps": self.steps,
            "period_ms": self.period_s * 1e3,
            "realtime": self.realtime,
            "missed_deadlines": self.missed,
            "wall_s": self.wall_s,
            "achieved_hz": self.steps / self.wall_s if self.wall_s > 0 else float("nan"),
            "cycle": s(self.cycle_ms),
            "act": s(self.act_ms),
            "io": s(self.io_ms),
            "jitter": s(self.jitter_ms),
        }

    def table(self) -> str:
        m = self.summary()
        lines = [
            f"{m['steps']} steps at {1e3 / m['period_ms']:.0f} Hz ({'real time' if self.realtime else 'as fast as possible'}): "
            f"{m['missed_deadlines']} missed deadlines, {m['wall_s']:.2f} s wall, {m['achieved_hz']:.2f} Hz achieved",
            f"{'ms':<28}{'mean':>9}{'p50':>9}{'p99':>9}{'max':>9}",
        ]
        for key, label in (
            ("act", "Policy.act"),
            ("io", "robot read + send"),
            ("cycle", "cycle (read+act+send)"),
            ("jitter", "start jitter"),
        ):
            r = m[key]
            lines.append(
                f"{label:<28}{r['mean']:>9.2f}{r['p50']:>9.2f}{r['p99']:>9.2f}{r['max']:>9.2f}"
            )
        return "\n".join(lines)


def run_loop(
    policy,
    robot: Robot,
    steps: int,
    *,
    period_s: float | None = None,
    realtime: bool = True,
    on_step: Callable | None = None,
    progress: bool = False,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> LoopStats:
    """Run ``steps`` control cycles: read -> ``policy.act`` -> send, at ``period_s`` (default: the artifact's 0.1 s).

    Deadlines are absolute (start + k * period), so per-cycle jitter does not accumulate.
    A cycle whose work overruns the period is counted in ``missed``; the loop then starts
    the next cycle immediately and re-bases the schedule (no burst of catch-up cycles).
    ``realtime=False`` never sleeps (as fast as possible; deadlines are still counted).
    ``on_step(k, command, states)`` is called after each send (logging, recording).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    period = float(period_s if period_s is not None else policy.control_dt)
    stats = LoopStats(period_s=period, realtime=realtime)
    policy.reset()
    bar = None
    if progress:
        bar = tqdm(total=steps, desc="robot loop", unit="step", dynamic_ncols=True)
    t_begin = clock()
    scheduled = t_begin
    try:
        for k in range(steps):
            t0 = clock()
            stats.jitter_ms.append((t0 - scheduled) * 1e3)
            image = robot.read_image()
            states = np.asarray(robot.read_arm_states())
            t1 = clock()
            cmd = policy.act(image, states[0], states[1])
            t2 = clock()
            robot.send_tcp_targets(cmd.tcp_pos, cmd.tcp_euler)
            robot.send_gripper(cmd.gripper_deg)
            t3 = clock()
            stats.cycle_ms.append((t3 - t0) * 1e3)
            stats.act_ms.append((t2 - t1) * 1e3)
            stats.io_ms.append(((t1 - t0) + (t3 - t2)) * 1e3)
            if cmd.released:
                stats.released_at.append(k)
            if on_step is not None:
                on_step(k, cmd, states)
            if bar is not None:
                bar.update(1)
            now = clock()
            if not realtime:
                stats.missed += int(now - t0 > period)
                scheduled = now
                continue
            deadline = scheduled + period
            if now > deadline:
                stats.missed += 1
                scheduled = now  # re-base: start the next cycle at once
            else:
                scheduled = deadline
                sleep(max(0.0, deadline - clock()))
    finally:
        if bar is not None:
            bar.close()
    stats.wall_s = clock() - t_begin
    return stats


__all__ = ["Robot", "LoopStats", "run_loop"]
