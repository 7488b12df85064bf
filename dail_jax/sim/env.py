"""Batched dual-arm env: pure functions on an immutable state pytree.

``Env`` holds only static things (the MuJoCo/MJX model and index arrays); all
changing quantities live in ``EnvState``, so ``reset``/``step`` compose with
``jit``, ``vmap`` and ``lax.scan`` without Python-side state (brax style).
One env instance per scene XML; tasks build theirs with ``Env(xml_path)`` and
place objects with ``reset_to(..., object_qpos=...)``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from dail_jax.sim import constants as C
from dail_jax.sim import controller
from dail_jax.sim import fast_mjx
from dail_jax.sim import kinematics as K
from dail_jax.sim import mujoco_cpu


@struct.dataclass
class EnvState:
    """Everything that changes during a rollout (one world; vmap adds a batch axis)."""

    data: mjx.Data
    step: jax.Array  # int32 control steps taken
    key: jax.Array  # PRNG key (raw uint32[2])
    failed: jax.Array  # bool: world frozen after a failure
    fail_reason: jax.Array  # int32: constants.FAIL_* code of the first failure


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    xml_path: str = C.PICK_XML
    substeps: int = C.SUBSTEPS
    ik_iters: int = controller.IK_ITERS
    # reset(key) randomisation: uniform joint noise (rad) around HOME_Q and
    # uniform xy jitter (m) of every free body around its XML position.
    arm_q_noise: float = 0.0
    object_xy_noise: float = 0.0
    # solver overrides for experiments/benchmarks ("" / 0 = as in the XML).
    solver: str = ""  # "newton" | "cg"
    iterations: int = 0
    ls_iterations: int = 0
    impratio: float = 0.0  # friction-to-normal impedance ratio; 0 = as in the XML
    # MJX's tree passes (kinematics, com_pos, crb, com_vel, rne, passive, camlight) and position
    # integration vectorised (sim/fast_mjx.py): mjx.step in under half the operations, the same
    # physics up to float32 rounding. False: MJX's own.
    fast_mjx: bool = True
    # > 0: the gripper follows the binary close signal alone (close -> GRIPPER_CLOSE_CMD_DEG, open ->
    # this angle) and the action's continuous dg is ignored; 0: open grippers move by dg. Why: a
    # policy's dg for an idle gripper is integrated step after step, so a small bias closes it
    # unasked (docs/TRAINING.md, "Why a policy fails").
    gripper_open_cmd_deg: float = 0.0


# What mjx.step both reads and writes (MuJoCo's integrated state; its inputs -- ctrl, applied
# forces, mocap, eq_active -- it only reads): Env.substeps restores these after its extra step, so
# the physics is exactly the n substeps'. Fields an mjx version lacks are skipped.
STATE_FIELDS = (
    "time",
    "qpos",
    "qvel",
    "act",
    "history",
    "qacc_warmstart",
    "plugin_state",
    "plastic",
)


def _state(d: mjx.Data) -> dict:
    return {f: getattr(d, f) for f in STATE_FIELDS if hasattr(d, f)}


def put_model(m: mujoco.MjModel) -> mjx.Model:
    """``mjx.put_model`` with its arrays *uncommitted* (see ``uncommitted``)."""
    return uncommitted(mjx.put_model(m))


def uncommitted(tree):
    """The tree's jax arrays as uncommitted, strongly typed copies (made from numpy).

    Uncommitted, so that a program for any device may close over them: ``mjx.put_model``/
    ``put_data`` commit them to the first device, and with jax's simplified jaxpr constants a
    program placed elsewhere (the evaluator's host-side reset, a mesh of several devices) refuses
    them as "incompatible devices". Strong types, because weak ones compile mjx.step twice
    (mujoco #2306)."""
    return jax.tree.map(
        lambda x: jnp.asarray(np.asarray(x)) if isinstance(x, jax.Array) else x, tree
    )


class Env:
    """Dual-UR5 scene + Cartesian controller at 10 Hz (see docs/SIM.md)."""

    def __init__(self, config: EnvConfig | None = None, **overrides):
        cfg = dataclasses.replace(config or EnvConfig(), **overrides)
        self.config = cfg
        m = mujoco_cpu.load_model(cfg.xml_path)
        if abs(m.opt.timestep * cfg.substeps - C.CONTROL_DT) > 1e-9:
            raise ValueError(
                f"timestep {m.opt.timestep} x substeps {cfg.substeps} != control dt {C.CONTROL_DT}"
            )
        if cfg.solver:
            m.opt.solver = {
                "newton": mujoco.mjtSolver.mjSOL_NEWTON,
                "cg": mujoco.mjtSolver.mjSOL_CG,
            }[cfg.solver]
        if cfg.iterations:
            m.opt.iterations = cfg.iterations
        if cfg.ls_iterations:
            m.opt.ls_iterations = cfg.ls_iterations
        if cfg.impratio:
            m.opt.impratio = float(cfg.impratio)
        self.mj_model = m
        self.mjx_model = put_model(m)
        fast = cfg.fast_mjx
        if fast:
            fast_mjx.install()  # patches MJX's private stages; fails here, before any compile, on an untested MJX
        self.kinematics = fast_mjx.kinematics if fast else mjx.kinematics
        self.mjx_step = fast_mjx.step if fast else mjx.step
        joint = mujoco.mjtObj.mjOBJ_JOINT
        act = mujoco.mjtObj.mjOBJ_ACTUATOR
        self._bases = np.stack([K.base_to_world(a) for a in C.ARMS]).astype(
            np.float32
        )  # (2, 4, 4) world
        self.arm_qadr = np.stack([mujoco_cpu.arm_qpos_adr(m, a) for a in C.ARMS])  # (2, 6)
        self.finger_qadr = np.stack([mujoco_cpu.finger_qpos_adr(m, a) for a in C.ARMS])  # (2, 2)
        self.arm_act = np.stack([mujoco_cpu.ids(m, act, C.arm_joints(a)) for a in C.ARMS])
        self.finger_act = np.stack([mujoco_cpu.ids(m, act, C.finger_joints(a)) for a in C.ARMS])
        free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        self.object_names = tuple(mujoco.mj_id2name(m, joint, j) for j in free)
        self.object_qadr = np.array([m.jnt_qposadr[j] for j in free], dtype=np.int32).reshape(-1)
        self.object_dadr = np.array([m.jnt_dofadr[j] for j in free], dtype=np.int32).reshape(-1)
        d0 = mujoco_cpu.home_data(m)
        self._data0 = uncommitted(mjx.put_data(m, d0))
        self._object_qpos0 = (
            np.stack([d0.qpos[a : a + 7] for a in self.object_qadr]) if free else np.zeros((0, 7))
        )

    # ------------------------------------------------------------------ reset
    def reset(self, key: jax.Array) -> EnvState:
        """Home arms (+ optional noise), open grippers, objects at XML poses (+ optional xy jitter)."""
        key, k_arm, k_obj = jax.random.split(key, 3)
        arm_q = jnp.asarray(np.stack([C.HOME_Q[a] for a in C.ARMS]), jnp.float32)
        arm_q = arm_q + self.config.arm_q_noise * jax.random.uniform(
            k_arm, arm_q.shape, jnp.float32, -1.0, 1.0
        )
        obj = jnp.asarray(self._object_qpos0, jnp.float32)
        jit = self.config.object_xy_noise * jax.random.uniform(
            k_obj, (obj.shape[0], 2), jnp.float32, -1.0, 1.0
        )
        obj = obj.at[:, :2].add(jit)
        return self.reset_to(key, arm_q=arm_q, object_qpos=obj)

    def reset_to(self, key: jax.Array, arm_q=None, object_qpos=None, grip_deg=None) -> EnvState:
        """State with given arm joints (2, 6), free-body poses (n_obj, 7: xyz + wxyz quat), grippers (2,) deg.

        Position servos are set to hold the given pose. None keeps the default.
        """
        d = self._data0
        qpos = d.qpos
        if arm_q is not None:
            qpos = qpos.at[self.arm_qadr.reshape(-1)].set(
                jnp.asarray(arm_q, jnp.float32).reshape(-1)
            )
        if grip_deg is not None:
            tr = K.travel_from_gripper_angle(jnp.asarray(grip_deg, jnp.float32), jnp)
            qpos = qpos.at[self.finger_qadr].set(jnp.broadcast_to(tr[:, None], (2, 2)))
        if object_qpos is not None and len(self.object_qadr):
            idx = (self.object_qadr[:, None] + np.arange(7)[None]).reshape(-1)
            qpos = qpos.at[idx].set(jnp.asarray(object_qpos, jnp.float32).reshape(-1))
        ctrl = qpos[self.mj_model.jnt_qposadr[self.mj_model.actuator_trnid[:, 0]]]
        d = d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel), ctrl=ctrl)
        d = self.kinematics(self.mjx_model, d)
        return EnvState(
            data=d,
            step=jnp.zeros((), jnp.int32),
            key=jnp.asarray(key),
            failed=jnp.zeros((), bool),
            fail_reason=jnp.zeros((), jnp.int32),
        )

    # ------------------------------------------------------------ observation
    def arm_q(self, data: mjx.Data) -> jax.Array:
        return data.qpos[self.arm_qadr]  # (2, 6)

    def gripper_deg(self, data: mjx.Data) -> jax.Array:
        return K.gripper_angle_from_travel(
            jnp.mean(data.qpos[self.finger_qadr], axis=-1), jnp
        )  # (2,)

    def tcp_poses(self, data: mjx.Data):
        """World TCP positions (2, 3) and rotations (2, 3, 3) from qpos via the DH FK (== MJCF by contract)."""
        return jax.vmap(lambda tb, q: K.tcp_pose_and_jacobian(tb, q, jnp)[:2])(
            self._bases, self.arm_q(data)
        )

    def arm_states(self, data: mjx.Data) -> jax.Array:
        """(20,) = [left 10, right 10] per docs/ARCHITECTURE.md (world frame, degrees for g)."""
        pos, rot = self.tcp_poses(data)
        g = self.gripper_deg(data)
        return K.pose_to_arm_state(pos, rot, g, jnp).reshape(20)  # both arms at once (batched)

    def observation(self, state: EnvState) -> jax.Array:
        """The 20 arm-state entries of the 22-d policy state (gaze is prepended by the task)."""
        return self.arm_states(state.data)

    # ------------------------------------------------------------------- step
    def step(self, state: EnvState, action: jax.Array, close: jax.Array) -> EnvState:
        """One 10 Hz control step from the paper's action.

        action (14,): per arm [dx dy dz dalpha dbeta dgamma dg] added to the
        *measured* arm state (the action is a difference of recorded states);
        close (2,): 1 = close, the gripper command goes to GRIPPER_CLOSE_CMD_DEG.
        """
        return self.physics(state, self.control(state.data, action, close))

    def control(self, data: mjx.Data, action, close) -> jax.Array:
        """The actuator command (nu,) of one control step: paper action -> targets -> IK."""
        return self.ctrl_to_rot(data, *self.targets_from_action(data, action, close))

    def targets_from_action(self, data: mjx.Data, action, close):
        """Paper action -> absolute targets (pos (2, 3), rot (2, 3, 3), gripper command (2,) deg)."""
        a = jnp.asarray(action, jnp.float32).reshape(2, 7)
        pos, rot = self.tcp_poses(data)
        eul = jax.vmap(lambda r: K.mat_to_euler(r, jnp))(rot)
        g = self.gripper_deg(data)
        tgt_rot = jax.vmap(lambda e: K.euler_to_mat(e, jnp))(eul + a[:, 3:6])
        grip = jnp.clip(g + a[:, 6], 0.0, C.GRIPPER_OPEN_DEG)
        if self.config.gripper_open_cmd_deg > 0:
            grip = jnp.full_like(grip, self.config.gripper_open_cmd_deg)
        grip = jnp.where(jnp.asarray(close).reshape(2) > 0.5, C.GRIPPER_CLOSE_CMD_DEG, grip)
        return pos + a[:, :3], tgt_rot, grip

    def step_to(self, state: EnvState, tcp_pos, tcp_euler, grip_cmd_deg) -> EnvState:
        """One control step towards absolute world targets: pos (2, 3), Euler (2, 3), gripper command (2,) deg."""
        rot = jax.vmap(lambda e: K.euler_to_mat(e, jnp))(jnp.asarray(tcp_euler, jnp.float32))
        return self.step_to_rot(state, tcp_pos, rot, grip_cmd_deg)

    def step_to_rot(self, state: EnvState, tcp_pos, tcp_rot, grip_cmd_deg) -> EnvState:
        return self.physics(state, self.ctrl_to_rot(state.data, tcp_pos, tcp_rot, grip_cmd_deg))

    def ctrl_to_rot(self, data: mjx.Data, tcp_pos, tcp_rot, grip_cmd_deg) -> jax.Array:
        """Actuator command (nu,) for absolute TCP targets: IK for the arms, travel for the fingers."""
        q = self.arm_q(data)
        tcp_pos = jnp.asarray(tcp_pos, jnp.float32)
        q_cmd = jax.vmap(
            lambda tb, q, p, r: controller.solve_ik(tb, q, p, r, iters=self.config.ik_iters)
        )(self._bases, q, tcp_pos, jnp.asarray(tcp_rot, jnp.float32))
        travel = K.travel_from_gripper_angle(
            jnp.clip(jnp.asarray(grip_cmd_deg, jnp.float32), 0.0, C.GRIPPER_OPEN_DEG), jnp
        )
        ctrl = data.ctrl.at[self.arm_act.reshape(-1)].set(q_cmd.reshape(-1))
        ctrl = ctrl.at[self.finger_act].set(jnp.broadcast_to(travel[:, None], (2, 2)))
        return jnp.clip(
            ctrl, self.mjx_model.actuator_ctrlrange[:, 0], self.mjx_model.actuator_ctrlrange[:, 1]
        )

    def physics(self, state: EnvState, ctrl: jax.Array) -> EnvState:
        """Hold ctrl for one control period of substeps; freeze + flag the world if it goes non-finite."""
        return self.settle(state, self.substeps(state.data, ctrl))

    def substeps(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        """The MJX substeps of one control period with ``ctrl`` held, and everything derived from
        positions (body/geom/site poses, contacts, ...) computed at the final state.

        mjx.step derives those from the state it starts from, so after n steps they are one substep
        old. Rather than trace mjx.kinematics as well (about as many ops again as half of mjx.step,
        which the compile pays for), the scan runs one more step and then puts back the n-th step's
        state (STATE_FIELDS): the physics is the n steps', the derived fields the final state's, for
        1/n more physics work.
        """
        m, n = self.mjx_model, self.config.substeps

        def sub(carry, i):
            d, saved = carry
            saved = jax.tree.map(lambda new, old: jnp.where(i == n, new, old), _state(d), saved)
            return (self.mjx_step(m, d), saved), None

        d0 = data.replace(ctrl=ctrl)
        (d1, saved), _ = jax.lax.scan(sub, (d0, _state(d0)), jnp.arange(n + 1, dtype=jnp.int32))
        return d1.replace(**saved)

    def settle(self, state: EnvState, d1: mjx.Data) -> EnvState:
        """``state`` advanced to ``d1`` (the substeps' result); a world that went non-finite keeps
        its old data and is flagged failed."""
        ok = jnp.all(jnp.isfinite(d1.qpos)) & jnp.all(jnp.isfinite(d1.qvel))
        bad_now = ~ok & ~state.failed
        keep_old = state.failed | ~ok
        d_out = jax.tree.map(lambda new, old: jnp.where(keep_old, old, new), d1, state.data)
        return state.replace(
            data=d_out,
            step=state.step + jnp.where(keep_old, 0, 1).astype(jnp.int32),
            failed=state.failed | ~ok,
            fail_reason=jnp.where(bad_now, C.FAIL_NONFINITE, state.fail_reason).astype(jnp.int32),
        )

    # --------------------------------------------------------------- rollouts
    def rollout(self, state: EnvState, actions, closes):
        """lax.scan of step over actions (T, 14), closes (T, 2); returns (final state, arm states (T, 20))."""

        def body(s, ac):
            s = self.step(s, ac[0], ac[1])
            return s, self.arm_states(s.data)

        return jax.lax.scan(body, state, (actions, closes))

    def rollout_to(self, state: EnvState, tcp_pos, tcp_euler, grip_cmd_deg):
        """lax.scan of step_to over absolute targets (T, 2, 3), (T, 2, 3), (T, 2)."""

        def body(s, tg):
            s = self.step_to(s, *tg)
            return s, self.arm_states(s.data)

        return jax.lax.scan(body, state, (tcp_pos, tcp_euler, grip_cmd_deg))
