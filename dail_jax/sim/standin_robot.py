"""A CPU MuJoCo stand-in for the real dual-UR5 robot (implements ``dail_jax.deploy.robot.Robot``).

Plain ``mujoco`` stepping of the same scene XML the MJX env uses, the same
DH-Jacobian DLS controller (``controller.solve_ik``, numpy path) and the same
gripper mapping, so a command means here what it means in ``Env.step_to``.
The head_left image comes from the pure-JAX ray-cast camera (``render.render``
on ``render.Poses`` of the CPU MjData), jitted once: MuJoCo's OpenGL renderer
needs an EGL/OSMesa context that a headless CPU box does not have, and the JAX
camera is the one the training data was rendered with (docs/EXPORT.md has the
measured times).

Time: a real robot moves while the policy thinks. The stand-in is lazy instead:
the first read after a send steps one control period (``SUBSTEPS`` physics
steps) and renders the new frame, so one loop cycle = one 0.1 s of simulated
time regardless of wall-clock time, and the cost of simulating shows up as the
robot's I/O time in the loop statistics, not as policy latency.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from dail_jax.sim import constants as C
from dail_jax.sim import controller
from dail_jax.sim import kinematics as K
from dail_jax.sim import mujoco_cpu
import jax
from dail_jax.sim import render


class RobotError(RuntimeError):
    """The simulated robot went non-finite (a real driver would raise on a protective stop)."""


def scene_for_task(task: str) -> str:
    """Scene XML for a task name: ``constants.<TASK>_XML`` (e.g. PICK_XML)."""
    path = getattr(C, f"{task.upper()}_XML", None)
    if path is None:
        known = sorted(
            n[:-4].lower() for n in dir(C) if n.endswith("_XML") and n != "BASE_SCENE_XML"
        )
        raise ValueError(
            f"no scene XML for task {task!r} in dail_jax.sim.constants (have: {', '.join(known)}); "
            f"pass --scene path/to/scene.xml"
        )
    return path


class StandInRobot:
    """Dual UR5 in CPU MuJoCo behind the ``Robot`` protocol."""

    def __init__(
        self,
        xml_path: str = C.PICK_XML,
        image_size: tuple[int, int] = (256, 256),
        camera: str = C.POLICY_CAMERA,
        object_xy_noise: float = 0.0,
        seed: int = 0,
        ik_iters: int = controller.IK_ITERS,
    ):

        self.model = m = mujoco_cpu.load_model(xml_path)
        if abs(m.opt.timestep * C.SUBSTEPS - C.CONTROL_DT) > 1e-9:
            raise ValueError(
                f"{xml_path}: timestep {m.opt.timestep} x {C.SUBSTEPS} substeps != {C.CONTROL_DT} s"
            )
        self.data = d = mujoco_cpu.home_data(m)
        rng = np.random.default_rng(seed)
        for j in range(m.njnt):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE and object_xy_noise > 0:
                a = m.jnt_qposadr[j]
                d.qpos[a : a + 2] += rng.uniform(-object_xy_noise, object_xy_noise, 2)
        mujoco.mj_forward(m, d)
        self.ik_iters = ik_iters
        self._arm_qadr = np.stack([mujoco_cpu.arm_qpos_adr(m, a) for a in C.ARMS])
        self._finger_qadr = np.stack([mujoco_cpu.finger_qpos_adr(m, a) for a in C.ARMS])
        act = mujoco.mjtObj.mjOBJ_ACTUATOR
        self._arm_act = np.stack([mujoco_cpu.ids(m, act, C.arm_joints(a)) for a in C.ARMS])
        self._finger_act = np.stack([mujoco_cpu.ids(m, act, C.finger_joints(a)) for a in C.ARMS])
        h, w = int(image_size[0]), int(image_size[1])
        cam = render.Camera.create(m, camera, h, w)
        scene = render.Scene.create(m)
        self._poses = render.Poses.from_data
        self._render = jax.jit(lambda p: render.render(cam, scene, p)[0])
        self._pending = False
        self._image = None
        self.sim_time_s = 0.0
        self.timing_ms = {"physics": [], "render": [], "ik": []}
        self._render_now()  # compiles the camera once, up front
        self.timing_ms["render"].clear()

    # ------------------------------------------------------------------ internals
    def _render_now(self) -> None:
        t = time.perf_counter()
        mujoco.mj_camlight(self.model, self.data)
        self._image = np.asarray(self._render(self._poses(self.data)))
        self.timing_ms["render"].append((time.perf_counter() - t) * 1e3)

    def _sync(self) -> None:
        """Advance one control period if a command was sent since the last observation."""
        if not self._pending:
            return
        t = time.perf_counter()
        for _ in range(C.SUBSTEPS):
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_kinematics(self.model, self.data)
        if not (np.all(np.isfinite(self.data.qpos)) and np.all(np.isfinite(self.data.qvel))):
            raise RobotError(f"simulation went non-finite at t = {self.sim_time_s:.1f} s")
        self.sim_time_s += C.CONTROL_DT
        self.timing_ms["physics"].append((time.perf_counter() - t) * 1e3)
        self._pending = False
        self._render_now()

    def arm_q(self) -> np.ndarray:
        return self.data.qpos[self._arm_qadr].copy()

    # ------------------------------------------------------------------ Robot protocol
    def read_image(self) -> np.ndarray:
        self._sync()
        return self._image

    def read_arm_states(self) -> np.ndarray:
        self._sync()
        q = self.arm_q()
        g = K.gripper_angle_from_travel(self.data.qpos[self._finger_qadr].mean(axis=-1))
        out = []
        for i, arm in enumerate(C.ARMS):
            p, r, _ = K.tcp_pose_and_jacobian(arm, q[i], np)
            out.append(K.pose_to_arm_state(p, r, g[i], np))
        return np.stack(out)

    def send_tcp_targets(self, pos, euler) -> None:
        t = time.perf_counter()
        pos = np.asarray(pos, np.float64).reshape(2, 3)
        euler = np.asarray(euler, np.float64).reshape(2, 3)
        q = self.arm_q()
        for i, arm in enumerate(C.ARMS):
            q_cmd = controller.solve_ik(
                arm, q[i], pos[i], K.euler_to_mat(euler[i], np), iters=self.ik_iters, xp=np
            )
            self.data.ctrl[self._arm_act[i]] = q_cmd
        self._clip_ctrl()
        self._pending = True
        self.timing_ms["ik"].append((time.perf_counter() - t) * 1e3)

    def send_gripper(self, deg) -> None:
        deg = np.clip(np.asarray(deg, np.float64).reshape(2), 0.0, C.GRIPPER_OPEN_DEG)
        travel = K.travel_from_gripper_angle(deg)
        for i in range(2):
            self.data.ctrl[self._finger_act[i]] = travel[i]
        self._clip_ctrl()
        self._pending = True

    def _clip_ctrl(self) -> None:
        lo, hi = self.model.actuator_ctrlrange[:, 0], self.model.actuator_ctrlrange[:, 1]
        lim = self.model.actuator_ctrllimited.astype(bool)
        self.data.ctrl[lim] = np.clip(self.data.ctrl[lim], lo[lim], hi[lim])

    def timing_summary(self) -> dict:
        return {
            k: {"mean": float(np.mean(v)), "p99": float(np.percentile(v, 99)), "n": len(v)}
            for k, v in self.timing_ms.items()
            if v
        }


__all__ = ["StandInRobot", "RobotError", "scene_for_task"]
