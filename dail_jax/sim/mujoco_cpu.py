"""The same scene in plain (C) MuJoCo: viewer, cross-checks, CPU baselines.

Nothing here is used inside jit; it exists so tests and tools can ask the C
engine the same question the MJX path answers and compare.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dail_jax.sim import constants as C


def load_model(xml_path: str = C.PICK_XML) -> mujoco.MjModel:
    """Load a scene XML; a bad path gives one clear line, not a parser traceback."""
    try:
        return mujoco.MjModel.from_xml_path(xml_path)
    except (ValueError, FileNotFoundError) as e:
        raise ValueError(f"could not load scene {xml_path!r}: {str(e).splitlines()[0]}") from None


def ids(m: mujoco.MjModel, kind: mujoco.mjtObj, names) -> np.ndarray:
    out = []
    for n in names:
        i = mujoco.mj_name2id(m, kind, n)
        if i < 0:
            raise KeyError(f"{kind.name} {n!r} not in model")
        out.append(i)
    return np.asarray(out, dtype=np.int32)


def arm_qpos_adr(m: mujoco.MjModel, arm: str) -> np.ndarray:
    return m.jnt_qposadr[ids(m, mujoco.mjtObj.mjOBJ_JOINT, C.arm_joints(arm))]


def finger_qpos_adr(m: mujoco.MjModel, arm: str) -> np.ndarray:
    return m.jnt_qposadr[ids(m, mujoco.mjtObj.mjOBJ_JOINT, C.finger_joints(arm))]


def home_data(m: mujoco.MjModel, grip_deg: float = C.GRIPPER_OPEN_DEG) -> mujoco.MjData:
    """MjData with both arms at HOME_Q, grippers at grip_deg, ctrl holding that pose."""
    d = mujoco.MjData(m)
    travel = grip_deg * C.FINGER_TRAVEL / C.GRIPPER_OPEN_DEG
    for arm in C.ARMS:
        d.qpos[arm_qpos_adr(m, arm)] = C.HOME_Q[arm]
        d.qpos[finger_qpos_adr(m, arm)] = travel
    set_ctrl_from_qpos(m, d)
    mujoco.mj_forward(m, d)
    return d


def set_ctrl_from_qpos(m: mujoco.MjModel, d: mujoco.MjData) -> None:
    """Position servos hold the current joint positions (actuator i drives joint trnid)."""
    d.ctrl[:] = d.qpos[m.jnt_qposadr[m.actuator_trnid[:, 0]]]


def site_pose_in_body(m: mujoco.MjModel, d: mujoco.MjData, site: str, body: str) -> np.ndarray:
    """4x4 pose of a site expressed in a body's frame (after mj_kinematics)."""
    s = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    tb = np.eye(4)
    tb[:3, :3] = d.xmat[b].reshape(3, 3)
    tb[:3, 3] = d.xpos[b]
    ts = np.eye(4)
    ts[:3, :3] = d.site_xmat[s].reshape(3, 3)
    ts[:3, 3] = d.site_xpos[s]
    return np.linalg.inv(tb) @ ts
