"""Synthetic operator gaze: a world target projected into ``head_left`` plus human-like noise.

Why synthetic: the paper recorded an eye-tracker on a human teleoperator; our
experts are scripts, so the gaze must be made. The gaze model only needs the
properties the policy relies on (gaze sits on the object that matters for the
current phase, and jumps between objects when the phase changes), plus the
imperfections a real eye-tracker trace has, so that the gaze predictor does not
learn a too-clean signal. Numbers (defaults, see docs/TASKS.md):

* Fixation jitter: isotropic Gaussian, sigma = ``jitter_deg`` = 0.7 deg of
  visual angle per step (fixational eye movements + tracker noise are
  ~0.5-1 deg).
* Target switch: when the projected target jumps by more than
  ``switch_threshold`` (normalised units) in one step, the gaze stays on the
  old fixation for a latency of ``lag_min``..``lag_max`` = 2..4 control steps
  (200-400 ms; saccade latency is ~200 ms plus the decision to move on), then
  lands on the new target in one step (a saccade lasts ~30-80 ms, under one
  10 Hz step) with a landing error sigma = ``landing_deg`` = 1.0 deg.
* Between switches the fixation follows a moving target by smooth pursuit,
  closing ``pursuit_gain`` = 0.7 of the remaining error per step (which also
  removes the landing error within a few steps).

Projection follows MuJoCo's pinhole camera exactly (as ``dail_jax.sim.render``
and ``mj_ray``): camera frame = ``cam_xmat`` columns, looking along -z, +y up;
``fovy`` is the vertical field of view; x = col / W, y = row / H, origin at the
top-left pixel corner.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np
from flax import struct

from dail_jax.sim import constants as C


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.camera = C.POLICY_CAMERA
    c.aspect = 1.0  # image W / H the gaze is expressed for (policy images are square)
    c.jitter_deg = 0.7
    c.landing_deg = 1.0
    c.lag_min = 2
    c.lag_max = 4
    c.switch_threshold = 0.06
    c.pursuit_gain = 0.7
    c.enabled_noise = True  # False: gaze = exact projection (tests, debugging)
    return c


@struct.dataclass
class GazeState:
    key: jax.Array
    fix: jax.Array  # (2,) noiseless fixation point (normalised)
    last_target: jax.Array  # (2,) projection of the target at the previous step
    lag: jax.Array  # int32 steps left before the saccade to the new target

    @classmethod
    def zeros(cls, key) -> "GazeState":
        return cls(
            key=jnp.asarray(key),
            fix=jnp.full((2,), 0.5, jnp.float32),
            last_target=jnp.full((2,), 0.5, jnp.float32),
            lag=jnp.zeros((), jnp.int32),
        )


def camera_id(env, name: str) -> int:
    i = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if i < 0:
        raise KeyError(f"no camera {name!r} in the scene")
    return int(i)


def project(env, data, point, camera: str = C.POLICY_CAMERA, aspect: float = 1.0):
    """World point (3,) -> (normalised (x, y) in the image, depth along the view axis)."""
    cid = camera_id(env, camera)
    fovy = float(env.mj_model.cam_fovy[cid])
    th = math.tan(math.radians(fovy) / 2.0)
    pos = data.cam_xpos[cid]
    mat = data.cam_xmat[cid].reshape(3, 3)
    pc = mat.T @ (jnp.asarray(point, jnp.float32) - pos)
    depth = -pc[2]
    z = jnp.maximum(depth, 1e-6)
    u = pc[0] / z / (th * aspect)  # in [-1, 1] across the image width
    v = pc[1] / z / th
    return jnp.stack([0.5 * (1.0 + u), 0.5 * (1.0 - v)]).astype(jnp.float32), depth


def deg_to_norm(env, deg: float, camera: str = C.POLICY_CAMERA, aspect: float = 1.0) -> np.ndarray:
    """A visual angle (deg) near the image centre in normalised (x, y) units."""
    fovy = float(env.mj_model.cam_fovy[camera_id(env, camera)])
    th = math.tan(math.radians(fovy) / 2.0)
    ny = 0.5 * math.tan(math.radians(deg)) / th
    return np.array([ny / aspect, ny], np.float32)


def init(cfg, env, data, target_point, key) -> GazeState:
    p, _ = project(env, data, target_point, cfg.camera, cfg.aspect)
    return GazeState(key=jnp.asarray(key), fix=p, last_target=p, lag=jnp.zeros((), jnp.int32))


def step(cfg, env, data, state: GazeState, target_point):
    """One 10 Hz step of the gaze process -> (observed gaze (2,) in [0, 1], new state)."""
    p, _ = project(env, data, target_point, cfg.camera, cfg.aspect)
    key, k_lag, k_land, k_jit = jax.random.split(state.key, 4)
    land_sd = jnp.asarray(deg_to_norm(env, cfg.landing_deg, cfg.camera, cfg.aspect))
    jit_sd = jnp.asarray(deg_to_norm(env, cfg.jitter_deg, cfg.camera, cfg.aspect))
    noise = 1.0 if cfg.enabled_noise else 0.0

    switched = jnp.linalg.norm(p - state.last_target) > cfg.switch_threshold
    new_lag = (
        jax.random.randint(k_lag, (), cfg.lag_min, cfg.lag_max + 1)
        if cfg.enabled_noise
        else jnp.int32(0)
    )
    in_lag = state.lag > 0
    # lag counting down: the saccade fires on the step it reaches 0.
    lag = jnp.where(in_lag, state.lag - 1, jnp.where(switched, new_lag, 0)).astype(jnp.int32)
    saccade = (in_lag & (lag == 0)) | (~in_lag & switched & (lag == 0))
    landed = p + noise * land_sd * jax.random.normal(k_land, (2,))
    pursued = state.fix + cfg.pursuit_gain * (p - state.fix)
    fix = jnp.where(saccade, landed, jnp.where(lag > 0, state.fix, pursued))
    gaze = jnp.clip(fix + noise * jit_sd * jax.random.normal(k_jit, (2,)), 0.0, 1.0)
    return gaze.astype(jnp.float32), GazeState(
        key=key, fix=fix.astype(jnp.float32), last_target=p, lag=lag
    )
