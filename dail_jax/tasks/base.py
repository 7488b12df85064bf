"""The task interface: sampler, subtask detectors, expert, gaze target, metrics.

A task is a static Python object (scene, index arrays, config) plus pure
functions of pytrees, so that everything composes with ``jit``/``vmap``/
``lax.scan`` (brax / mujoco_playground style). All changing quantities live in
two immutable pytrees: the sim's :class:`~dail_jax.sim.env.EnvState` and the
task's :class:`TaskState` below.

Contract every task keeps (ChangeHands and KnotTying build on it):

* ``sample_init(key) -> Init``: arm joints, free-body poses and task
  parameters (e.g. a goal pose) drawn from the ranges in the task's config.
* ``reset_from_init(init, key) -> (EnvState, TaskState)``; ``reset(key)`` is both.
* ``detect(env_state, task_state) -> (S,) bool``: the instantaneous subtask
  conditions from SIMULATOR STATE ONLY (plus ``task_state.params``, which holds
  what the scene cannot: goals, initial heights). They never read expert
  memory, so the evaluation code scores learned policies with the same code.
* ``update(env_state, task_state) -> task_state``: after each control step,
  latches ``achieved`` / ``first_step`` from ``detect`` (the expert's and the
  labels' memory), scores ``success`` / ``success_step`` (:func:`score_step`:
  cumulative and persistent, what every success rate reports) and advances the
  expert's phase machine (``expert_transition``).
* ``expert(env_state, task_state, key) -> (action (14,), close (2,))`` in the
  paper's format (docs/ARCHITECTURE.md), computed closed-loop from the
  current sim state so it recovers from perturbations.
* ``gaze_target(env_state, task_state) -> (3,)`` world point the operator
  looks at in the current phase (projected by :mod:`dail_jax.tasks.gaze`).
* ``metrics(env_state, task_state) -> dict`` at episode end.
"""

from __future__ import annotations

import sys

import ml_collections
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from dail_jax.sim import constants as C
from dail_jax.sim import kinematics as K
from dail_jax.sim.env import Env, EnvConfig, EnvState
from dail_jax.tasks import gaze as gaze_lib

NO_SUBTASK = -1  # same value as dail_jax.data.NO_SUBTASK
HOLD_STEPS = 10  # default config.success_hold_steps (score_step)
ARM_SIDE = (1.0, -1.0)  # world-y sign of the left and the right arm's side of the table
IDLE_KEY = (
    0x1D1E  # folded into the reset key for the idle motion (the other reset draws keep their keys)
)


@struct.dataclass
class Init:
    """Everything an episode starts from (one world). ``params`` are task-specific floats (goal pose, ...)."""

    arm_q: jax.Array  # (2, 6) rad
    object_qpos: (
        jax.Array
    )  # (n_obj, 7) xyz + wxyz quaternion of every free body, in Env.object_names order
    grip_deg: jax.Array  # (2,)
    params: jax.Array  # (P,) float32


@struct.dataclass
class TaskState:
    """Per-world task memory: the detectors' latched flags (expert and label memory), the scored
    successes (:func:`score_step`) and the expert's phase machine."""

    achieved: (
        jax.Array
    )  # (S,) bool: subtask condition has been met at some step (latched, order-free)
    first_step: jax.Array  # (S,) int32: control step it was first met (-1 = never)
    success: jax.Array  # (S,) bool: subtask COUNTS (cumulative + persistent, score_step)
    success_step: jax.Array  # (S,) int32: control step it counted (-1 = never)
    streak: jax.Array  # (S,) int32: consecutive control steps its condition has held up to now
    phase: jax.Array  # int32 expert phase (task-specific enum)
    phase_steps: jax.Array  # int32 control steps spent in the current phase
    memory: jax.Array  # (M,) float32 expert scratch (latched targets, retries, ...)
    params: jax.Array  # (P,) float32 from Init (goals etc.; detectors may read these)
    gaze: gaze_lib.GazeState
    step: jax.Array  # int32 control steps taken
    idle: (
        jax.Array
    )  # (2, 18) float32 per-arm idle motion: offset (6) in [-1, 1], frequency (6) Hz, phase (6)


def default_base_config() -> ml_collections.ConfigDict:
    """Fields every task config has (a task's default_config() extends this)."""
    c = ml_collections.ConfigDict()
    c.episode_steps = 100  # control steps at 10 Hz
    c.tail_steps = 5  # steps kept after the last subtask succeeds (recording is cut there)
    # Scoring (score_step): subtask k counts once its condition has held this many consecutive
    # control steps and subtasks 1..k-1 have counted (at that step or before).
    c.success_hold_steps = HOLD_STEPS
    c.memory_size = 8
    c.gaze = gaze_lib.default_config()
    # expert speed limits per control step
    c.max_dpos = 0.025  # m
    c.max_drot = 0.15  # rad
    c.max_dgrip = 20.0  # deg
    c.home_q_noise = 0.0  # rad, uniform joint noise of the initial arm pose around HOME_Q
    # physics overrides (see EnvConfig; "" / 0 = as in the XML)
    c.solver = ""
    c.iterations = 0
    c.ls_iterations = 0  # line-search steps per solver iteration (the XML's: 8)
    # sim/fast_mjx.py in place of MJX's tree passes (mjx.step in under half the operations, the
    # same physics up to float32 rounding); False = MJX's own
    c.fast_mjx = True
    # Friction-to-normal impedance ratio. The XML default (1) lets a pinched object creep out of
    # the pads (soft-contact slip, measured ~0.9 mm per control step for the apple); a higher
    # impratio makes friction stiffer (docs/TASKS.md has the measurements). 0 = as in the XML.
    c.impratio = 10.0
    # True: the grippers follow the binary close signal only (open = config.open_deg), the paper's
    # binary gripper signal; False: an open gripper moves by the action's dg (KnotTying's experts
    # open to several angles). See sim.env.EnvConfig.gripper_open_cmd_deg.
    c.binary_gripper = False
    add_idle_config(c)
    return c


def add_idle_config(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The idle arm's operator-like motion in the experts (``Task.idle_offset``): a per-episode
    hold offset (uniform within +-offset) plus a slow wobble (one sinusoid per position/Euler
    component, frequency uniform in freq_hz, random phase), as a teleoperator's resting hand
    drifts. It makes the idle arm's states vary, uncorrelated with the working arm's actions: the
    paper's distraction. ``scale`` multiplies all of it (0 = a fixed hold pose; the evaluator's
    distraction ablation sets it)."""
    c.idle = ml_collections.ConfigDict()
    c.idle.scale = 1.0
    c.idle.offset_m = 0.03  # per-episode hold offset, each of x, y, z
    c.idle.offset_deg = 4.0  # ... and each Euler angle
    c.idle.amplitude_m = 0.02  # wobble amplitude, each of x, y, z
    c.idle.amplitude_deg = 3.0  # ... and each Euler angle
    c.idle.freq_hz = (0.05, 0.3)  # wobble frequencies (a resting human hand: slow)
    # speed limits of an idle arm per control step: the wobble needs < 4 mm and 0.6 deg; a faster
    # move to the offset would jerk a held object out of the pads
    c.idle.max_dpos = 0.006
    c.idle.max_drot = 0.02
    return c


def add_grasp_config(c: ml_collections.ConfigDict, **overrides) -> ml_collections.ConfigDict:
    """Fields of the approach / descend / close / lift experts that grasp an object (Pick,
    ChangeHands, KnotTying), with their shared defaults; ``overrides`` set task-specific values."""
    c.descend_speed = 0.015  # m per control step on the way down to a grasp
    c.close_steps = 5  # steps the gripper closes before the hold is checked
    c.lift_timeout = 20  # steps to reach the lift height holding the object before re-approaching
    c.descend_timeout = 20  # steps of descent before closing anyway
    c.open_deg = C.GRIPPER_OPEN_DEG  # opening while approaching
    for k, v in overrides.items():
        if k not in c:
            raise KeyError(f"add_grasp_config: unknown field {k!r}; has {', '.join(c.keys())}")
        c[k] = v
    return c


def score_step(success, success_step, streak, now, step, hold_steps):
    """One control step of the scoring every success rate reports (one world; (S,) arrays).

    ``now`` is the detectors' instantaneous condition after step ``step``. A condition's streak
    counts the consecutive steps it has held; subtask k COUNTS (``success``, latched from then on,
    ``success_step`` = this step) once its streak reaches ``hold_steps`` while subtasks 1..k-1 have
    counted, at this step or before. So a condition met for a moment counts for nothing, one met
    before the subtasks it follows counts only if it still holds once they have counted, and the
    last one must have held ``hold_steps`` steps when the episode ends. ``hold_steps`` = 1 gives
    cumulative scoring without persistence. Returns (success, success_step, streak).
    """
    streak = jnp.where(now, streak + 1, 0).astype(jnp.int32)
    persists = streak >= hold_steps
    ok, out = jnp.bool_(True), []
    for k in range(success.shape[0]):  # cumulative: k counts only after 1..k-1 (unrolled over S)
        s_k = success[k] | (ok & persists[k])
        out.append(s_k)
        ok = ok & s_k
    new_success = jnp.stack(out)
    new_step = jnp.where(new_success & ~success, step, success_step).astype(jnp.int32)
    return new_success, new_step, streak


def cleared_scores(ts: "TaskState") -> "TaskState":
    """``ts`` with nothing achieved or scored (a fresh episode's detector and scoring memory)."""
    S = ts.achieved.shape[0]
    none = jnp.full((S,), -1, jnp.int32)
    return ts.replace(
        achieved=jnp.zeros((S,), bool),
        first_step=none,
        success=jnp.zeros((S,), bool),
        success_step=none,
        streak=jnp.zeros((S,), jnp.int32),
    )


def yaw_quat(yaw):
    """wxyz quaternion(s) of a rotation by ``yaw`` (rad, any shape) about world z."""
    yaw = jnp.asarray(yaw)
    z = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), z, z, jnp.sin(yaw / 2)], -1)


class Task:
    """Base class; subclasses set NAME, XML, SUBTASKS, N_PARAMS and implement the abstract methods.

    A task's config function is the module-level ``default_config()`` of the file that defines
    the subclass (one per task file); :meth:`default_config` finds it, so a subclass does not repeat it.
    """

    NAME: str = ""
    XML: str = ""
    SUBTASKS: tuple[str, ...] = ()
    N_PARAMS: int = 0
    HAS_IDLE_ARM: bool = False  # one arm waits or holds while the other works (``idle_arms``)

    def __init__(self, config: ml_collections.ConfigDict | None = None):
        self.config = config if config is not None else self.default_config()
        cfg = self.config
        binary = bool(cfg.get("binary_gripper", False))
        self.env = Env(
            EnvConfig(
                xml_path=self.XML,
                solver=cfg.solver,
                iterations=cfg.iterations,
                ls_iterations=int(cfg.get("ls_iterations", 0)),  # older saved configs lack it
                impratio=float(cfg.impratio or 0.0),
                fast_mjx=bool(cfg.get("fast_mjx", True)),
                gripper_open_cmd_deg=float(cfg.get("open_deg", C.GRIPPER_OPEN_DEG))
                if binary
                else 0.0,
            )
        )
        m = self.env.mj_model
        self.mj_model = m
        self.pad_geoms = np.array(
            [
                [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{a}_pad_{s}") for s in "ab"]
                for a in C.ARMS
            ],
            np.int32,
        )  # (2 arms, 2 pads)
        self.table_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, C.TABLE_GEOM)
        self.home_q = np.stack([C.HOME_Q[a] for a in C.ARMS]).astype(np.float32)

    # ------------------------------------------------------------------ config
    @classmethod
    def default_config(cls) -> ml_collections.ConfigDict:
        """The ``default_config()`` of the module defining this class (or the nearest base class
        whose module has one; the base fields alone if none does)."""
        for k in cls.__mro__:
            fn = getattr(sys.modules.get(k.__module__), "default_config", None)
            if k is not Task and callable(fn):
                return fn()
        return default_base_config()

    @property
    def name(self) -> str:
        return self.NAME

    @property
    def subtask_names(self) -> tuple[str, ...]:
        return self.SUBTASKS

    @property
    def num_subtasks(self) -> int:
        return len(self.SUBTASKS)

    @property
    def episode_steps(self) -> int:
        return int(self.config.episode_steps)

    # ------------------------------------------------------------ name lookup
    def geom_id(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if i < 0:
            raise KeyError(f"geom {name!r} not in scene {self.XML}")
        return int(i)

    def body_id(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise KeyError(f"body {name!r} not in scene {self.XML}")
        return int(i)

    def geom_ids(self, names) -> np.ndarray:
        """int32 ids of several geoms (KeyError naming the first missing one)."""
        return np.array([self.geom_id(n) for n in names], np.int32)

    def count_geoms(self, prefix: str) -> int:
        """How many geoms ``prefix0``, ``prefix1``, ... the scene has (e.g. the links of a rope)."""
        n = 0
        while mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, f"{prefix}{n}") >= 0:
            n += 1
        return n

    def object_index(self, name: str) -> int:
        """Index of a free body (its joint name) in Init.object_qpos."""
        try:
            return self.env.object_names.index(name)
        except ValueError:
            raise KeyError(
                f"no free joint {name!r} in {self.XML}; has {self.env.object_names}"
            ) from None

    # ---------------------------------------------------------------- reset
    def sample_init(self, key: jax.Array) -> Init:
        raise NotImplementedError

    def default_object_qpos(self) -> np.ndarray:
        return np.asarray(self.env._object_qpos0, np.float32)

    def sample_arm_q(self, key: jax.Array) -> jax.Array:
        """(2, 6) initial arm joints: HOME_Q + uniform(+-config.home_q_noise) per joint."""
        u = jax.random.uniform(key, (2, 6), jnp.float32, -1, 1)
        return jnp.asarray(self.home_q) + self.config.home_q_noise * u

    def make_init(self, key_arm: jax.Array, object_qpos, params=(), grip_deg=None) -> Init:
        """Init with sampled arm joints (``sample_arm_q(key_arm)``) and the grippers at ``grip_deg``
        (default ``config.open_deg``, else fully open)."""
        if grip_deg is None:
            grip_deg = self.config.get("open_deg", C.GRIPPER_OPEN_DEG)
        return Init(
            arm_q=self.sample_arm_q(key_arm),
            object_qpos=object_qpos,
            grip_deg=jnp.full((2,), grip_deg, jnp.float32),
            params=jnp.asarray(params, jnp.float32).reshape(self.N_PARAMS),
        )

    def reset_from_init(self, init: Init, key: jax.Array) -> tuple[EnvState, TaskState]:
        k_env, k_gaze = jax.random.split(key)
        s = self.env.reset_to(
            k_env, arm_q=init.arm_q, object_qpos=init.object_qpos, grip_deg=init.grip_deg
        )
        S = self.num_subtasks
        ts = TaskState(
            achieved=jnp.zeros((S,), bool),
            first_step=jnp.full((S,), -1, jnp.int32),
            success=jnp.zeros((S,), bool),
            success_step=jnp.full((S,), -1, jnp.int32),
            streak=jnp.zeros((S,), jnp.int32),
            phase=jnp.zeros((), jnp.int32),
            phase_steps=jnp.zeros((), jnp.int32),
            memory=jnp.zeros((self.config.memory_size,), jnp.float32),
            params=jnp.asarray(init.params, jnp.float32).reshape(self.N_PARAMS),
            gaze=gaze_lib.GazeState.zeros(k_gaze),
            step=jnp.zeros((), jnp.int32),
            idle=self.sample_idle(jax.random.fold_in(key, IDLE_KEY)),
        )
        ts = self.init_task_state(s, ts)
        return s, ts.replace(
            gaze=gaze_lib.init(
                self.config.gaze, self.env, s.data, self.gaze_target(s, ts), ts.gaze.key
            )
        )

    def sample_idle(self, key: jax.Array) -> jax.Array:
        """(2, 18) idle-motion parameters of one episode (see ``add_idle_config``)."""
        lo, hi = self.config.idle.freq_hz
        k_off, k_f, k_ph = jax.random.split(key, 3)
        return jnp.concatenate(
            [
                jax.random.uniform(k_off, (2, 6), jnp.float32, -1.0, 1.0),
                jax.random.uniform(k_f, (2, 6), jnp.float32, lo, hi),
                jax.random.uniform(k_ph, (2, 6), jnp.float32, 0.0, 2 * np.pi),
            ],
            -1,
        )

    def idle_offset(self, ts: TaskState, scale=None) -> tuple[jax.Array, jax.Array]:
        """(2, 3) position (m) and (2, 3) Euler (rad) offsets of each arm's idle pose at this step.
        A task's expert adds them to the hold/home target of an arm that is not working. ``scale``
        (default ``config.idle.scale``) multiplies the config's offsets and amplitudes (the
        evaluator's distraction ablation, ``tasks.overrides.IdlePartnerOverride``)."""
        c = self.config.idle
        off, freq, phase = ts.idle[:, :6], ts.idle[:, 6:12], ts.idle[:, 12:]
        t = ts.step.astype(jnp.float32) * C.CONTROL_DT
        deg = np.pi / 180.0
        off_scale = jnp.asarray([c.offset_m] * 3 + [c.offset_deg * deg] * 3, jnp.float32)
        amp = jnp.asarray([c.amplitude_m] * 3 + [c.amplitude_deg * deg] * 3, jnp.float32)
        wave = jnp.sin(2 * np.pi * freq * t + phase)
        d = off_scale * off + amp * wave
        # sideways only outwards (left arm +y, right arm -y), so an idle arm never drifts toward the
        # working arm or its object
        outward = off_scale[1] * jnp.abs(off[:, 1]) + amp[1] * 0.5 * (1.0 + wave[:, 1])
        d = d.at[:, 1].set(outward * jnp.asarray(ARM_SIDE, jnp.float32))
        d = (c.scale if scale is None else scale) * d
        return d[:, :3], d[:, 3:]

    def idle_arms(
        self, env_state: EnvState, ts: TaskState
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The arms the operator is not working with at this step (their states are the paper's
        distraction): (idle (2,) bool, holding (2,) bool: an idle arm that keeps an object it finished
        with, anchor (2, 3): the pose an arm that becomes idle now rests about). Tasks with an idle
        arm (``HAS_IDLE_ARM``) define it; the default is none."""
        del env_state, ts
        home = jnp.asarray(np.stack([C.HOME_TCP_POS[a] for a in C.ARMS]), jnp.float32)
        return jnp.zeros((2,), bool), jnp.zeros((2,), bool), home

    def init_task_state(self, env_state: EnvState, ts: TaskState) -> TaskState:
        """Hook: fill memory/params that depend on the reset sim state."""
        return ts

    def reset(self, key: jax.Array) -> tuple[EnvState, TaskState]:
        k_init, k_reset = jax.random.split(key)
        return self.reset_from_init(self.sample_init(k_init), k_reset)

    # ---------------------------------------------------------- detectors
    def detect(self, env_state: EnvState, ts: TaskState) -> jax.Array:
        """(S,) bool instantaneous subtask conditions (sim state + ts.params only)."""
        raise NotImplementedError

    def update(self, env_state: EnvState, ts: TaskState) -> TaskState:
        """Called after every control step: latch detectors, score (score_step), advance the expert
        phase machine."""
        step = ts.step + 1
        now = self.detect(env_state, ts)
        new = now & ~ts.achieved
        success, success_step, streak = score_step(
            ts.success,
            ts.success_step,
            ts.streak,
            now,
            step,
            int(self.config.get("success_hold_steps", HOLD_STEPS)),
        )
        ts = ts.replace(
            achieved=ts.achieved | now,
            first_step=jnp.where(new, step, ts.first_step),
            step=step,
            success=success,
            success_step=success_step,
            streak=streak,
        )
        phase, memory = self.expert_transition(env_state, ts)
        changed = phase != ts.phase
        return ts.replace(
            phase=phase,
            memory=memory,
            phase_steps=jnp.where(changed, 0, ts.phase_steps + 1).astype(jnp.int32),
        )

    def current_subtask(self, ts: TaskState) -> jax.Array:
        """Index of the subtask the operator is working on: the first not yet achieved; -1 when all are."""
        idx = jnp.argmin(ts.achieved.astype(jnp.int32))  # first False
        return jnp.where(jnp.all(ts.achieved), NO_SUBTASK, idx).astype(jnp.int32)

    def success(self, ts: TaskState) -> jax.Array:
        """(S,) bool: the scored subtask successes (cumulative + persistent, score_step)."""
        return ts.success

    def metrics(self, env_state: EnvState, ts: TaskState) -> dict:
        """Episode-end numbers (per world). Subclasses add task metrics."""
        out = {f"success_{n}": ts.success[i] for i, n in enumerate(self.SUBTASKS)}
        out.update({f"first_step_{n}": ts.success_step[i] for i, n in enumerate(self.SUBTASKS)})
        out["success_all"] = jnp.all(ts.success)
        return out

    # -------------------------------------------------------------- expert
    def expert_transition(self, env_state: EnvState, ts: TaskState) -> tuple[jax.Array, jax.Array]:
        """(new phase, new memory) from the sim state after a step."""
        raise NotImplementedError

    def expert(
        self, env_state: EnvState, ts: TaskState, key: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        raise NotImplementedError

    def gaze_target(self, env_state: EnvState, ts: TaskState) -> jax.Array:
        raise NotImplementedError

    def noise_mask(self, env_state: EnvState, ts: TaskState) -> jax.Array:
        """(2,) per-arm factor on injected action noise (1 = perturb). Tasks switch it off where a
        perturbation would end the episode rather than teach a recovery (e.g. an arm holding an object)."""
        return jnp.ones((2,), jnp.float32)

    # --------------------------------------------------------- sim helpers
    def tcp(self, env_state: EnvState):
        """TCP positions (2, 3), Euler (2, 3), gripper angles (2,) deg of both arms."""
        d = env_state.data
        pos, rot = self.env.tcp_poses(d)
        eul = jax.vmap(lambda r: K.mat_to_euler(r, jnp))(rot)
        return pos, eul, self.env.gripper_deg(d), rot

    def geom_pos(self, env_state: EnvState, geom: int) -> jax.Array:
        return env_state.data.geom_xpos[geom]

    def pad_contact(self, env_state: EnvState, obj_geoms, margin: float = 2e-3) -> jax.Array:
        """(2 arms, 2 pads) bool: pad touches any geom in obj_geoms (contact distance < margin)."""
        d = env_state.data
        con = (
            d._impl.contact if hasattr(d, "_impl") else d.contact
        )  # mjx >= 3.3 moved it (deprecation)
        g = con.geom  # (ncon, 2)
        near = con.dist < margin
        obj = jnp.isin(g, jnp.asarray(obj_geoms, jnp.int32))  # (ncon, 2)
        pads = jnp.asarray(self.pad_geoms).reshape(-1)
        hit = []
        for p in pads:
            pair = ((g[:, 0] == p) & obj[:, 1]) | ((g[:, 1] == p) & obj[:, 0])
            hit.append(jnp.any(pair & near))
        return jnp.stack(hit).reshape(2, 2)

    def between_pads(self, env_state: EnvState, arm: int, point, radius) -> jax.Array:
        """Geometric hold test: a ball (point, radius) sits between arm's pads and they are closed on it."""
        d = env_state.data
        pos, rot = self.env.tcp_poses(d)
        local = rot[arm].T @ (
            point - pos[arm]
        )  # TCP frame: fingers slide along x, pads span z in [-0.07, 0.01]
        g = self.env.gripper_deg(d)[arm]
        half_gap = K.travel_from_gripper_angle(g, jnp)
        return (
            (jnp.abs(local[0]) < half_gap)
            & (jnp.abs(local[1]) < 0.012 + 0.5 * radius)
            & (local[2] > -0.07)
            & (local[2] < 0.01 + 0.5 * radius)
            & (2 * half_gap < 2 * radius + 0.004)
        )

    def move_action(
        self, env_state: EnvState, tgt_pos, tgt_eul, tgt_grip, close, max_dpos=None, max_drot=None
    ):
        """Paper action (14,) moving each arm toward absolute targets, speed-limited per control step.

        tgt_pos (2, 3), tgt_eul (2, 3), tgt_grip (2,) deg, close (2,) {0,1}; max_dpos, max_drot (2,)
        or scalar (default: the config's).
        """
        cfg = self.config
        pos, eul, g, _ = self.tcp(env_state)
        dp = tgt_pos - pos
        lim = jnp.broadcast_to(
            jnp.asarray(cfg.max_dpos if max_dpos is None else max_dpos, jnp.float32), (2,)
        )
        n = jnp.linalg.norm(dp, axis=-1, keepdims=True)
        dp = dp * jnp.minimum(1.0, lim[:, None] / jnp.maximum(n, 1e-9))
        rlim = jnp.broadcast_to(
            jnp.asarray(cfg.max_drot if max_drot is None else max_drot, jnp.float32), (2,)
        )
        de = jnp.clip(K.wrap_angle(tgt_eul - eul, jnp), -rlim[:, None], rlim[:, None])
        dg = jnp.clip(tgt_grip - g, -cfg.max_dgrip, cfg.max_dgrip)
        action = jnp.concatenate([dp, de, dg[:, None]], axis=-1).reshape(14)
        return action.astype(jnp.float32), jnp.asarray(close, jnp.float32).reshape(2)
