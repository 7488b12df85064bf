"""Names and numbers shared by the scene XML, the env and every task.

Kept in one module (mujoco_playground style) so a renamed joint or site fails
loudly at import time in one place instead of silently in a task.
"""

from __future__ import annotations

import os

import numpy as np

ASSETS_DIR = os.path.join(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "assets"
)
BASE_SCENE_XML = os.path.join(ASSETS_DIR, "base_scene.xml")
PICK_XML = os.path.join(ASSETS_DIR, "pick.xml")

ARMS = ("left", "right")
JOINT_SUFFIXES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
FINGER_SUFFIXES = ("finger_a", "finger_b")


def arm_joints(arm: str) -> tuple[str, ...]:
    """UR-ordered joint names of one arm."""
    return tuple(f"{arm}_{s}" for s in JOINT_SUFFIXES)


def finger_joints(arm: str) -> tuple[str, ...]:
    return tuple(f"{arm}_{s}" for s in FINGER_SUFFIXES)


LEFT_JOINTS = arm_joints("left")
RIGHT_JOINTS = arm_joints("right")
BASE_BODIES = ("left_base", "right_base")
FLANGE_SITES = ("left_flange", "right_flange")
TCP_SITES = ("left_tcp", "right_tcp")
# Actuator names: one position servo per arm joint (same name as the joint) and
# one per finger slide joint (same name as the finger joint).
ARM_ACTUATORS = LEFT_JOINTS + RIGHT_JOINTS
FINGER_ACTUATORS = finger_joints("left") + finger_joints("right")
# Finger geoms that are allowed to touch objects (the only robot geoms with contacts).
FINGER_PAD_GEOMS = ("left_pad_a", "left_pad_b", "right_pad_a", "right_pad_b")
TABLE_GEOM = "table"

CAMERAS = ("head_left", "head_right")
POLICY_CAMERA = "head_left"

# World frame: z up, table top at z = TABLE_Z (world origin on the table top,
# midway between the two arm bases).
TABLE_Z = 0.0

# UR5 standard DH parameters (Universal Robots, "DH parameters for calculations
# of kinematics and dynamics"). a_i, d_i in metres, alpha_i in radians.
UR5_D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
UR5_A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
UR5_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
UR5_MASS = np.array([3.7, 8.393, 2.275, 1.219, 1.219, 0.1879])

# Arm bases in the world frame (both upright on the table top, rotated 180 deg
# about z so that shoulder_pan = 0 points the arm along +x, toward the table).
BASE_POS = {"left": np.array([0.0, 0.35, TABLE_Z]), "right": np.array([0.0, -0.35, TABLE_Z])}
BASE_YAW = {"left": np.pi, "right": np.pi}

# TCP: on the flange z axis, between the finger pads, TCP_OFFSET metres past
# the flange; same orientation as the flange frame.
TCP_OFFSET = 0.12

# Gripper: two fingers on slide joints, each travelling 0..FINGER_TRAVEL metres
# (gap = 2 * travel). The "gripper angle" g is linear in the opening:
# g = GRIPPER_OPEN_DEG * travel / FINGER_TRAVEL; g = 0 means pads touching.
FINGER_TRAVEL = 0.045
GRIPPER_OPEN_DEG = 60.0
GRIPPER_CLOSE_CMD_DEG = 5.0

# Control: 10 Hz, physics at TIMESTEP (must match assets/base_scene.xml).
CONTROL_DT = 0.1
TIMESTEP = 0.005
SUBSTEPS = int(round(CONTROL_DT / TIMESTEP))

# Home joint configuration (UR order) per arm: TCP pointing straight down,
# HOME_TCP_POS[arm] in world (checked in tests/sim/test_kinematics.py).
HOME_TCP_POS = {
    "left": np.array([0.40, 0.20, TABLE_Z + 0.25]),
    "right": np.array([0.40, -0.20, TABLE_Z + 0.25]),
}
# Solved once with DLS on the DH FK (elbow up, wrist down); pasted so that
# importing constants never runs an optimiser.
HOME_EULER = np.array([np.pi, 0.0, 0.0])
HOME_Q = {
    "left": np.array([-0.6171, -1.7359, 1.8794, -1.7143, -1.5708, -2.1879]),
    "right": np.array([0.1004, -1.7359, 1.8794, -1.7143, -1.5708, -1.4704]),
}

# Failure reason codes stored per world in the env state.
FAIL_NONE = 0
FAIL_NONFINITE = 1
