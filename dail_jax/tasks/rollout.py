"""Batched expert rollouts: vmap over worlds, lax.scan over control steps, one jit.

Per world and control step t the scan records what a teleoperation log holds:
the ``head_left`` image and the 22-d state at t (before acting), the gaze, the
expert's CLEAN action/close labels, the subtask label (the phase the operator
is in) and the action actually EXECUTED (label + injected noise). Rendering
runs inside the same scan so the whole episode is one XLA program (GPU does it).

Noise injection with recovery (DART-like): with probability ``prob`` per step a
perturbation segment of ``len_min``..``len_max`` steps starts, during which a
constant random offset (sd ``pos_sd`` m, ``rot_sd`` rad per component) is
added to the executed Δpose. The expert sees the perturbed state next step and
its label is the correction from there, so a policy learns to recover. Tasks may
mask the noise per arm (``Task.noise_mask``), e.g. Pick does not perturb an arm
that holds its lifted object (two flat pads on a sphere drop it when jerked).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import struct

from dail_jax.sim import render as render_lib
from dail_jax.tasks import base
from dail_jax.tasks import gaze as gaze_lib

SEED_MOD = 2**31 - 1


def default_noise_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.prob = 0.0  # per-step probability that a perturbation segment starts (0 = off)
    c.len_min = 2
    c.len_max = 4
    c.pos_sd = 0.006  # m per step, per axis
    c.rot_sd = 0.02  # rad per step, per axis
    c.grip_sd = 0.0  # deg per step
    return c


def demo_noise_config() -> ml_collections.ConfigDict:
    """The noise used when generating demonstrations (off-nominal states with corrective labels)."""
    c = default_noise_config()
    c.prob = 0.05
    return c


@struct.dataclass
class NoiseState:
    key: jax.Array
    remaining: jax.Array  # int32 steps left in the current segment
    offset: jax.Array  # (14,)


def noise_step(cfg, ns: NoiseState):
    """-> (offset to add to this step's executed action (14,), new state)."""
    key, k_start, k_len, k_off = jax.random.split(ns.key, 4)
    start = (ns.remaining <= 0) & (jax.random.uniform(k_start) < cfg.prob)
    length = jax.random.randint(k_len, (), cfg.len_min, cfg.len_max + 1)
    sd = jnp.asarray(([cfg.pos_sd] * 3 + [cfg.rot_sd] * 3 + [cfg.grip_sd]) * 2, jnp.float32)
    new_off = sd * jax.random.normal(k_off, (14,))
    remaining = jnp.where(start, length, ns.remaining)
    offset = jnp.where(start, new_off, ns.offset)
    active = remaining > 0
    out = jnp.where(active, offset, 0.0)
    return out, NoiseState(
        key=key, remaining=jnp.maximum(remaining - 1, 0).astype(jnp.int32), offset=offset
    )


def episode_seeds(seed: int, start: int, count: int) -> np.ndarray:
    """Per-episode integer seeds: episode i of a run with `seed` is reproducible from its own seed."""
    i = np.arange(start, start + count, dtype=np.int64)
    return ((np.int64(seed) * 1_000_003 + i * 7919 + 12345) % SEED_MOD).astype(np.int64)


def episode_keys(seeds) -> jax.Array:
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(np.asarray(seeds, np.uint32)))


class Rollout:
    """Builds the jitted batched rollout for one task. ``run(seeds) -> dict of numpy arrays``."""

    def __init__(
        self,
        task: base.Task,
        image_size: int | None = 256,
        noise=None,
        steps: int | None = None,
        block_size: int | None = 4096,
        render_worlds: int | None = 32,
    ):
        self.task = task
        self.steps = int(steps or task.episode_steps)
        self.image_size = image_size
        self.noise = noise if noise is not None else default_noise_config()
        if image_size:
            m = task.env.mj_model
            self.camera = render_lib.Camera.create(
                m, task.config.gaze.camera, image_size, image_size
            )
            self.scene = render_lib.Scene.create(m)
        self.block_size = block_size
        self.render_worlds = render_worlds
        self._fn = jax.jit(self.batch)

    def _start(self, key):
        """One world: sample the initial position and reset; also its per-step expert keys."""
        k_init, k_reset, k_noise, k_exp = jax.random.split(key, 4)
        s0, ts0 = self.task.reset_from_init(self.task.sample_init(k_init), k_reset)
        ns0 = NoiseState(
            key=k_noise, remaining=jnp.zeros((), jnp.int32), offset=jnp.zeros((14,), jnp.float32)
        )
        return (s0, ts0, ns0), jax.random.split(k_exp, self.steps)

    def _world_step(self, carry, k):
        """One world, one control step: gaze, expert label, noisy executed action, physics, detectors."""
        task, env = self.task, self.task.env
        s, ts, ns = carry
        target = task.gaze_target(s, ts)
        g, gs = gaze_lib.step(task.config.gaze, env, s.data, ts.gaze, target)
        ts = ts.replace(gaze=gs)
        arm = env.arm_states(s.data)
        action, close = task.expert(s, ts, k)
        off, ns = noise_step(self.noise, ns)
        executed = action + off * jnp.repeat(task.noise_mask(s, ts), 7)
        out = dict(
            state=jnp.concatenate([g, arm]),
            gaze=g,
            action=action,
            close=close,
            executed=executed,
            subtask=task.current_subtask(ts),
            phase=ts.phase,
        )
        s = env.step(s, executed, close)
        ts = task.update(s, ts)
        out["achieved"] = ts.achieved
        out["object_pos"] = (
            s.data.qpos[env.object_qadr[:, None] + np.arange(3)[None]]
            if len(env.object_qadr)
            else jnp.zeros((0, 3))
        )
        return (s, ts, ns), out

    def batch(self, keys):
        """All worlds (one per key) through one ``lax.scan``; per-step arrays come out world-major.

        The camera runs on the whole batch each step through ``render.render_batch`` (fixed-size
        world chunks) rather than inside a per-world vmap: on a GPU the vmapped camera's compile
        grew with the batch and did not finish at 256 worlds (docs/BENCHMARKS.md).
        """
        task = self.task
        carry, step_keys = jax.vmap(self._start)(keys)
        s0 = carry[0]

        def body(carry, k):
            out = {}
            if self.image_size:
                out["images"], _ = render_lib.render_batch(
                    self.camera, self.scene, carry[0].data, self.block_size, self.render_worlds
                )
            carry, o = jax.vmap(self._world_step)(carry, k)
            out.update(o)
            return carry, out

        (s, ts, _), traj = jax.lax.scan(body, carry, jnp.swapaxes(step_keys, 0, 1))
        traj = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traj)
        traj["success"] = jax.vmap(task.success)(ts)  # scored (tasks.base.score_step)
        traj["success_step"] = ts.success_step
        traj["first_step"] = ts.first_step  # latched: where the recording is cut (episode_length)
        traj["failed"] = s.failed
        traj["metrics"] = jax.vmap(task.metrics)(s, ts)
        traj["qpos0"] = s0.data.qpos
        traj["qvel0"] = s0.data.qvel
        return traj

    def run(self, seeds) -> dict:
        """Roll out one batch of worlds (one per seed); numpy outputs with a leading world axis."""
        out = self._fn(episode_keys(seeds))
        return jax.tree.map(np.asarray, jax.device_get(out))

    def lower(self, batch: int):
        return self._fn.lower(jnp.zeros((batch, 2), jnp.uint32))


def episode_length(task: base.Task, traj: dict, i: int) -> int:
    """Steps to keep for world i: up to the step the last subtask's condition was first met +
    tail_steps (all steps if one never was). The cut does not wait for the scoring's hold
    (config.success_hold_steps), so a longer episode_steps changes no kept episode's length."""
    T = traj["action"].shape[1]
    first = traj["first_step"][i]
    if np.all(first >= 0):
        return int(min(T, int(first.max()) + int(task.config.tail_steps)))
    return T
