"""Simulation core: dual-UR5 scene, kinematics, Cartesian controller, batched env.

Tasks build on: ``Env`` / ``EnvConfig`` / ``EnvState`` (env.py), the names and
numbers in ``constants``, the Euler/arm-state helpers in ``kinematics``, and
``mujoco_cpu`` for the same scene in plain MuJoCo. ``Env*`` are imported
lazily: importing mujoco.mjx prints warp-import noise, which CLIs that only
need constants (the viewer, error paths) should not show.
"""

from dail_jax.sim import constants, controller, kinematics, mujoco_cpu
from dail_jax.sim.constants import (
    ARMS,
    BASE_SCENE_XML,
    CONTROL_DT,
    FAIL_NONE,
    FAIL_NONFINITE,
    GRIPPER_CLOSE_CMD_DEG,
    GRIPPER_OPEN_DEG,
    PICK_XML,
    SUBSTEPS,
    TABLE_Z,
)
from dail_jax.sim.kinematics import arm_state_to_pose, pose_to_arm_state, wrap_angle

__all__ = [
    "ARMS",
    "BASE_SCENE_XML",
    "CONTROL_DT",
    "FAIL_NONE",
    "FAIL_NONFINITE",
    "GRIPPER_CLOSE_CMD_DEG",
    "GRIPPER_OPEN_DEG",
    "PICK_XML",
    "SUBSTEPS",
    "TABLE_Z",
    "Env",
    "EnvConfig",
    "EnvState",
    "arm_state_to_pose",
    "constants",
    "controller",
    "kinematics",
    "mujoco_cpu",
    "pose_to_arm_state",
    "wrap_angle",
]


def __getattr__(name):
    if name in ("Env", "EnvConfig", "EnvState"):
        # deferred on purpose: the env pulls in MJX, which the numpy-only users of sim never need
        from dail_jax.sim import env

        return getattr(env, name)
    raise AttributeError(f"module 'dail_jax.sim' has no attribute {name!r}")
