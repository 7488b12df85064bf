"""KnotTying (paper: goal-coordinated): a rope lies in a loose loop; the right hand picks up the
knot, the left grasps the rope's end A and pulls it out, the right releases and grasps end B; the
final tie (both arms stretch apart) is programmed, as in the paper.

Rope (assets/knot_tying.xml): ``N`` capsule links (free bodies joined by ``connect``
equalities); link 0 = end A, link N-1 = end B, link ``KNOT_LINK`` = the far side of the loop,
where the right hand picks the knot up. No rope self-contact: the knot is GEOMETRIC (the crossing
links pass through each other); see docs/TASKS_BIMANUAL.md.

Layout (rope-local frame, metres; rotated by the sampled yaw about end A's start): links 0-1
straight along +y, links 2-7 each bent 45 deg counter-clockwise (a 270 deg loop on the robot's
side), links 8-9 straight along +x, crossing the first tail: an "alpha" loop. End A lies to the
RIGHT (-y) of the knot link, so the left hand reaches across to it and the programmed release
(right hand to the right of the left by a margin) can only fire once the left has pulled the end
out past the right hand.

Subtasks (instantaneous conditions on sim state + ``params`` = end A's initial position):
* ``pick_up``: the knot link is held by the right hand (both right pads touch it, or its centre
  is between the closed right pads) and its lowest point is >= ``lift_height`` above the table.
* ``grasp``: end A (link 0) is held by the left hand.
* ``pull_out``: end A is held by the left hand, its centre has moved >= ``pull_dist`` from where
  it started, and it is out of the loop: >= ``pull_past`` to the left (+y) of the knot link's
  centre (it starts to the right of it, so a drift in any other direction does not count).
* ``release_and_pick``: end B is held by the right hand while end A is held by the left.

Per-subtask episodes (the paper recorded PickUp, Grasp, PullOut and ReleaseAndPick separately):
``config.init_subtask`` / ``config.last_subtask`` choose the range of subtasks an episode
covers (defaults: all four). For a later ``init_subtask`` the reset runs the (noise-free) expert
from the sampled layout until it reaches that subtask's first phase, and the episode starts there
(step 0; the pre-rolled sim state is the episode's initial state, so it can be re-rendered);
``subtask_names`` is the chosen range only, so success and the recording cut are per subtask.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from dail_jax.sim import constants as C
from dail_jax.sim import kinematics as K
from dail_jax.tasks import KNOT_TYING_SUBTASKS
from dail_jax.tasks import base
from dail_jax.tasks import gaze as gaze_lib
from dail_jax.tasks import overrides

KNOT_TYING_XML = os.path.join(C.ASSETS_DIR, "knot_tying.xml")
ALL_SUBTASKS = KNOT_TYING_SUBTASKS

(
    R_APPROACH,
    R_DESCEND,
    R_CLOSE,
    R_LIFT,
    L_APPROACH,
    L_DESCEND,
    L_CLOSE,
    L_PULL,
    R_RELEASE,
    R_APPROACH_B,
    R_DESCEND_B,
    R_CLOSE_B,
    STRETCH,
    DONE,
) = range(14)
PHASE_NAMES = (
    "right_approach",
    "right_descend",
    "right_close",
    "right_lift",
    "left_approach",
    "left_descend",
    "left_close",
    "left_pull",
    "right_release",
    "right_approach_b",
    "right_descend_b",
    "right_close_b",
    "stretch",
    "done",
)
# first expert phase of each subtask (where a per-subtask episode starts)
SUBTASK_START_PHASE = {
    "pick_up": R_APPROACH,
    "grasp": L_APPROACH,
    "pull_out": L_PULL,
    "release_and_pick": R_RELEASE,
}
# control-step budget per subtask (the episode length is the sum over the chosen range)
# >= 2x the step the expert's subtask counts at in its own episode (median: 29.5, 29.5, 16, 30.5; docs/TASKS.md)
SUBTASK_STEPS = {"pick_up": 60, "grasp": 60, "pull_out": 35, "release_and_pick": 65}
STRETCH_STEPS = 15

KNOT_LINK = 5
# in-plane bend (rad, counter-clockwise) at the start of each link: the alpha loop
LOOP_BENDS = np.deg2rad(np.array([0, 0, 45, 45, 45, 45, 45, 45, 0, 0], np.float64))

# memory layout
MEM_R_HOLD = slice(0, 3)  # right TCP where it closed on the knot (held there)
MEM_FIRED = 3  # programmed release has fired (0/1)
MEM_HOLD_LEFT = 4  # steps the release still holds the right hand open
MEM_STRETCH = slice(5, 7)  # (left y, right y) stretch targets, latched at STRETCH entry
MEM_L_SUB = 7  # left hand after the release: HOLDING, or re-grasping a lost end A (L_SUB_*)
MEM_L_STEPS = 8  # control steps in the current MEM_L_SUB state
L_HOLD, L_SUB_APPROACH, L_SUB_DESCEND, L_SUB_CLOSE = range(4)


def default_config() -> ml_collections.ConfigDict:
    c = base.default_base_config()
    c.init_subtask = "pick_up"
    c.last_subtask = "release_and_pick"
    c.episode_steps = (
        0  # 0 = the sum of SUBTASK_STEPS over the chosen range (+ STRETCH_STEPS at the end)
    )
    c.memory_size = 10  # MEM_* slots below
    c.home_q_noise = 0.03
    # sampler: end A's start (the rope's first point) and the layout's yaw
    c.end_x = (0.48, 0.54)
    c.end_y = (-0.10, -0.05)
    c.yaw_deg = (-15.0, 15.0)
    c.bend_noise_deg = 6.0  # uniform +- noise on each loop bend
    # detectors
    c.lift_height = 0.04  # knot link's lowest point above the table (m)
    c.pull_dist = 0.08  # end A moved at least this far from its start (m) ...
    c.pull_past = (
        0.04  # ... and its centre this far +y of the knot link's centre (pulled out of the loop)
    )
    # programmed release (paper Sec. V-C); same numbers as dail_jax.deploy.ReleaseRule
    c.release_margin = 0.05  # left TCP y - right TCP y (m)
    c.release_closed_deg = 15.0  # a hand is "closed" below this measured gripper angle
    c.release_hold_steps = 10
    # expert geometry
    c.approach_dz = 0.08  # right above the knot link before descending
    c.approach_a_dz = 0.14  # left above end A: its pads pass above the knot held at 10 cm
    c.rope_open_deg = (
        35.0  # opening for rope grasps (5.2 cm gap for a 1.8 cm rope): the open pads stay
    )
    #                         clear of the other hand's link while descending next to it
    c.grasp_z = 0.012  # TCP height at a grasp on the table (pad tips 2 mm above it)
    # an end link with another pad-touching link lying across it (end B over end A in the alpha
    # crossing, the dropped knot next to end B) is grasped off-centre, away from that link, so the
    # pads close on the end alone (they stopped on both links and the grasp failed)
    c.end_clear = (
        0.021  # pad half width (1.2 cm) + rope radius: wanted pad-edge clearance along the link
    )
    c.end_max_offset = 0.013  # at most this far from the link centre (pads stay on the 3.5 cm link)
    c.end_near = 0.035  # only for a link whose centre is this close to the end link's axis
    c.knot_lift_z = 0.10  # right TCP after picking the knot up
    c.pull_dy = 0.10  # left pulls end A to this far +y of the right hand ...
    c.pull_z = 0.10  # ... at this height
    c.release_dz = 0.06  # right rises this much after opening ...
    c.approach_b_dz = 0.14  # ... and comes down on end B from this high (its pads stay above end A)
    c.stretch_dy = 0.10  # programmed tie: each hand moves this far outward
    c.stretch_z = 0.12
    base.add_grasp_config(c, close_steps=4, lift_timeout=15, descend_timeout=15)
    return c


def programmed_release(
    left_state, right_state, fired, hold_left, margin=0.05, closed_deg=15.0, hold_steps=10
):
    """The paper's programmed release as a pure function (jit/vmap-able; mirrors deploy.ReleaseRule).

    Opens the right hand ONCE per episode, when both hands are closed (measured gripper angle
    < ``closed_deg``) and the right TCP is to the right of the left one by ``margin``
    (``y_left - y_right > margin``; right = -y), and keeps it open for ``hold_steps`` steps.
    ``left_state``/``right_state``: 10-d arm states (docs/ARCHITECTURE.md); ``fired`` bool,
    ``hold_left`` int32 from the previous step (start: False, 0).
    Returns ``(force_open, fired, hold_left)`` for this step.
    """
    both_closed = (left_state[9] < closed_deg) & (right_state[9] < closed_deg)
    trigger = ~fired & both_closed & ((left_state[1] - right_state[1]) > margin)
    hold = jnp.where(trigger, hold_steps, hold_left)
    force_open = hold > 0
    return force_open, fired | trigger, jnp.maximum(hold - 1, 0).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class ReleaseOverride(overrides.ActionOverride):
    """The paper's programmed release (Sec. V-C), as ``deploy.ReleaseRule`` but in JAX per world:
    open the right hand ONCE per episode when both hands are closed (measured angle below
    ``closed_deg``) and the right TCP is right of the left one (``y_left - y_right > margin_m``);
    hold it open for ``hold_steps`` steps so a lingering close signal cannot re-close it at once.
    """

    env: Any = None  # the task's Env (arm states from the sim state)
    margin_m: float = 0.05
    closed_deg: float = 15.0
    hold_steps: int = 10
    switch: str = "release"

    @property
    def switches(self):
        return (self.switch,)

    def init(self, env_state, task_state):
        return {"fired": jnp.full((), -1, jnp.int32), "hold": jnp.zeros((), jnp.int32)}

    def apply(self, on, env_state, task_state, carry, action, close):
        arm = self.env.arm_states(env_state.data)
        blocked = (carry["fired"] >= 0) | ~on[self.switch]  # fired already, or switched off
        active, fired, hold = programmed_release(
            arm[:10],
            arm[10:],
            blocked,
            carry["hold"],
            self.margin_m,
            self.closed_deg,
            self.hold_steps,
        )
        action = jnp.where(active, action.at[13].set(C.GRIPPER_OPEN_DEG), action)
        close = jnp.where(active, close.at[1].set(0.0), close)
        carry = {
            "fired": jnp.where(fired & ~blocked, env_state.step, carry["fired"]).astype(jnp.int32),
            "hold": hold,
        }
        return action, close, carry

    def events(self, carry):
        return {self.switch: carry["fired"]}


@dataclasses.dataclass(frozen=True)
class StretchTieOverride(overrides.ActionOverride):
    """The paper's programmed final tie: once the task's last subtask has counted (KnotTying: both
    rope ends held for ``success_hold_steps``, tasks.base.score_step), both hands stretch apart for ``steps`` steps, whatever the policy outputs: the
    left to +y, the right to -y by the task's ``stretch_dy`` at ``stretch_z``, grippers closed,
    orientation kept. The same motion as the expert's ``stretch`` phase; it comes after the last
    scored subtask, so it changes no success rate, only the tie metrics."""

    task: Any = None  # needs .config.stretch_dy/.stretch_z, .tcp(env_state), .move_action(...)
    steps: int = 15
    switch: str = "final_tie"

    @property
    def switches(self):
        return (self.switch,)

    def init(self, env_state, task_state):
        return {"fired": jnp.full((), -1, jnp.int32), "target": jnp.zeros((2, 3), jnp.float32)}

    def apply(self, on, env_state, task_state, carry, action, close):
        cfg = self.task.config
        pos, eul, _, _ = self.task.tcp(env_state)
        start = on[self.switch] & (carry["fired"] < 0) & task_state.success[-1]
        dy = jnp.asarray([cfg.stretch_dy, -cfg.stretch_dy], jnp.float32)
        tgt_new = jnp.stack(
            [pos[:, 0], pos[:, 1] + dy, jnp.full((2,), cfg.stretch_z, jnp.float32)], axis=-1
        )
        target = jnp.where(start, tgt_new, carry["target"])
        fired = jnp.where(start, env_state.step, carry["fired"]).astype(jnp.int32)
        active = (fired >= 0) & (env_state.step - fired < self.steps)
        a, c = self.task.move_action(
            env_state,
            target,
            eul,
            jnp.full((2,), C.GRIPPER_CLOSE_CMD_DEG, jnp.float32),
            jnp.ones((2,), jnp.float32),
        )
        return (
            jnp.where(active, a, action),
            jnp.where(active, c, close),
            {"fired": fired, "target": target},
        )

    def events(self, carry):
        return {self.switch: carry["fired"]}


def loop_layout(end_xy, yaw, bends, link_len):
    """Centres (N, 2) and headings (N,) of the links for a layout starting at end_xy."""
    heading = yaw + np.pi / 2 + jnp.cumsum(bends)
    d = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
    starts = end_xy + jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(link_len * d, axis=0)[:-1]], 0)
    return starts + 0.5 * link_len * d, heading


class KnotTying(base.Task):
    NAME = "knot_tying"
    XML = KNOT_TYING_XML
    SUBTASKS = ALL_SUBTASKS
    N_PARAMS = 2  # end A's initial (x, y)

    def __init__(self, config=None):
        cfg = config if config is not None else self.default_config()
        for k in ("init_subtask", "last_subtask"):
            if cfg[k] not in ALL_SUBTASKS:
                raise ValueError(
                    f"knot_tying config.{k}={cfg[k]!r}; choose one of {', '.join(ALL_SUBTASKS)}"
                )
        i0, i1 = ALL_SUBTASKS.index(cfg.init_subtask), ALL_SUBTASKS.index(cfg.last_subtask)
        if i1 < i0:
            raise ValueError(
                f"knot_tying config.last_subtask={cfg.last_subtask!r} comes before "
                f"init_subtask={cfg.init_subtask!r}"
            )
        self.sub_range = (i0, i1 + 1)
        self.SUBTASKS = ALL_SUBTASKS[
            i0 : i1 + 1
        ]  # this episode's subtasks (instance attribute on purpose)
        if not cfg.episode_steps:
            cfg.episode_steps = int(
                sum(SUBTASK_STEPS[s] for s in self.SUBTASKS)
                + (STRETCH_STEPS if i1 == len(ALL_SUBTASKS) - 1 else 0)
            )
        super().__init__(cfg)
        m = self.mj_model
        self.links = self.geom_ids([f"rope_{i}" for i in range(self.count_geoms("rope_"))])
        self.n_links = len(self.links)
        if self.n_links != len(LOOP_BENDS):
            raise ValueError(
                f"{self.XML} has {self.n_links} rope links; the layout expects {len(LOOP_BENDS)}"
            )
        self.radius = float(m.geom_size[self.links[0], 0])
        self.link_len = 2.0 * float(m.geom_size[self.links[0], 1])
        self.link_obj = np.array(
            [self.object_index(f"rope_{i}") for i in range(self.n_links)], np.int32
        )
        self.end_a, self.end_b, self.knot = (
            int(self.links[0]),
            int(self.links[-1]),
            int(self.links[KNOT_LINK]),
        )
        self.preroll_steps = int(sum(SUBTASK_STEPS[s] for s in ALL_SUBTASKS[:i0]))

    def programmed_override(self):
        """The paper's programmed behaviours, applied by the evaluator on top of any action source
        (switched off with ``--no-programmed-release`` / ``--no-programmed-tie``): the right-hand
        release, and the final tie when this episode's range ends with release_and_pick (the tie waits
        on the range's last subtask, so it must not run for an earlier one)."""
        cfg = self.config
        parts = [
            ReleaseOverride(
                env=self.env,
                margin_m=float(cfg.release_margin),
                closed_deg=float(cfg.release_closed_deg),
                hold_steps=int(cfg.release_hold_steps),
            )
        ]
        if self.sub_range[1] == len(ALL_SUBTASKS):
            parts.append(StretchTieOverride(task=self, steps=STRETCH_STEPS))
        return overrides.ComposedOverride(tuple(parts))

    # ------------------------------------------------------------- sampler
    def sample_init(self, key):
        cfg = self.config
        k_q, k_x, k_y, k_yaw, k_b = jax.random.split(key, 5)
        end = jnp.stack(
            [
                jax.random.uniform(k_x, (), jnp.float32, *cfg.end_x),
                jax.random.uniform(k_y, (), jnp.float32, *cfg.end_y),
            ]
        )
        yaw = jnp.deg2rad(jax.random.uniform(k_yaw, (), jnp.float32, *cfg.yaw_deg))
        noise = jnp.deg2rad(cfg.bend_noise_deg) * jax.random.uniform(
            k_b, (self.n_links,), jnp.float32, -1, 1
        )
        bends = jnp.asarray(LOOP_BENDS, jnp.float32) + jnp.where(
            jnp.asarray(LOOP_BENDS) > 0, noise, 0.0
        )
        centres, heading = loop_layout(end, yaw, bends, self.link_len)
        z = jnp.full((self.n_links, 1), self.radius + C.TABLE_Z + 1e-4, jnp.float32)
        quat = base.yaw_quat(heading)
        rows = jnp.concatenate([centres, z, quat], -1)
        obj = jnp.asarray(self.default_object_qpos()).at[self.link_obj].set(rows)
        return self.make_init(k_q, obj, params=centres[0])

    def reset_from_init(self, init, key):
        s, ts = super().reset_from_init(init, key)
        if self.preroll_steps == 0:
            return s, ts
        start = SUBTASK_START_PHASE[self.config.init_subtask]

        def body(carry, _):
            s, ts = carry
            a, c = self.expert(s, ts, jax.random.PRNGKey(0))
            s2 = self.env.step(s, a, c)
            ts2 = self.update(s2, ts)
            keep = ts.phase >= start  # reached: freeze
            pick = lambda new, old: jnp.where(keep, old, new)
            return (jax.tree.map(pick, s2, s), jax.tree.map(pick, ts2, ts)), None

        (s, ts), _ = jax.lax.scan(body, (s, ts), None, length=self.preroll_steps)
        ts = base.cleared_scores(ts).replace(
            step=jnp.zeros((), jnp.int32), phase_steps=jnp.zeros((), jnp.int32)
        )
        s = s.replace(step=jnp.zeros((), jnp.int32))
        return s, ts.replace(
            gaze=gaze_lib.init(
                self.config.gaze, self.env, s.data, self.gaze_target(s, ts), ts.gaze.key
            )
        )

    # ------------------------------------------------------------ geometry
    def link_pos(self, env_state, geom):
        return env_state.data.geom_xpos[geom]

    def link_axis(self, env_state, geom):
        return env_state.data.geom_xmat[geom][:, 2]

    def held_link(self, env_state, arm, geom):
        con = self.pad_contact(env_state, [geom])[arm]
        return jnp.all(con) | self.between_pads(
            env_state, arm, self.link_pos(env_state, geom), self.radius
        )

    def lowest_z(self, env_state, geom):
        p, ax = self.link_pos(env_state, geom), self.link_axis(env_state, geom)
        return p[2] - 0.5 * self.link_len * jnp.abs(ax[2]) - self.radius

    # ----------------------------------------------------------- detectors
    def detect_all(self, env_state, ts):
        """(4,) bool for ALL_SUBTASKS (the episode's range is sliced out in detect)."""
        cfg = self.config
        knot_held = self.held_link(env_state, 1, self.knot)
        lifted = self.lowest_z(env_state, self.knot) - C.TABLE_Z >= cfg.lift_height
        a_held = self.held_link(env_state, 0, self.end_a)
        p_a = self.link_pos(env_state, self.end_a)
        moved = jnp.linalg.norm(p_a[:2] - ts.params[:2])
        out = (
            p_a[1] - self.link_pos(env_state, self.knot)[1] >= cfg.pull_past
        )  # world +y = the left
        b_held = self.held_link(env_state, 1, self.end_b)
        return jnp.stack(
            [knot_held & lifted, a_held, a_held & (moved >= cfg.pull_dist) & out, b_held & a_held]
        )

    def detect(self, env_state, ts):
        return self.detect_all(env_state, ts)[self.sub_range[0] : self.sub_range[1]]

    def metrics(self, env_state, ts):
        out = super().metrics(env_state, ts)
        pos, _, _, _ = self.tcp(env_state)
        out.update(
            end_a_moved_m=jnp.linalg.norm(self.link_pos(env_state, self.end_a)[:2] - ts.params[:2]),
            rope_end_distance_m=jnp.linalg.norm(
                self.link_pos(env_state, self.end_a) - self.link_pos(env_state, self.end_b)
            ),
            hand_distance_m=jnp.linalg.norm(pos[0] - pos[1]),
            end_a_held_at_end=self.held_link(env_state, 0, self.end_a),
            end_b_held_at_end=self.held_link(env_state, 1, self.end_b),
            release_fired=ts.memory[MEM_FIRED] > 0.5,
        )
        return out

    # -------------------------------------------------------------- expert
    def _grasp_yaw(self, env_state, geom):
        """TCP yaw that puts the fingers across a link (TCP y along its axis), folded into [-pi/2, pi/2]."""
        ax = self.link_axis(env_state, geom)
        g = jnp.arctan2(ax[1], ax[0]) + np.pi / 2
        return (
            jnp.arctan2(jnp.sin(2 * g), jnp.cos(2 * g)) / 2
        )  # the gripper is symmetric under 180 deg yaw

    def _grasp_point(self, env_state, geom, away_from=None):
        p = self.link_pos(env_state, geom)
        if away_from is not None:
            cfg = self.config
            ax = self.link_axis(env_state, geom)
            rel = p - self.link_pos(env_state, away_from)
            d = rel @ ax  # along this link, from the other link's centre
            perp = jnp.linalg.norm(rel - d * ax)
            off = jnp.where(
                perp < cfg.end_near,
                jnp.clip(cfg.end_clear - jnp.abs(d), 0.0, cfg.end_max_offset),
                0.0,
            )
            p = p + jnp.where(d >= 0, 1.0, -1.0) * off * ax
        return jnp.stack(
            [
                p[0],
                p[1],
                jnp.maximum(
                    p[2] - self.radius + self.config.grasp_z, C.TABLE_Z + self.config.grasp_z
                ),
            ]
        )

    def release_now(self, env_state, ts):
        """(force_open, fired, hold_left) of the programmed release at this state."""
        cfg = self.config
        arm = self.env.arm_states(env_state.data)
        return programmed_release(
            arm[:10],
            arm[10:],
            ts.memory[MEM_FIRED] > 0.5,
            ts.memory[MEM_HOLD_LEFT].astype(jnp.int32),
            cfg.release_margin,
            cfg.release_closed_deg,
            cfg.release_hold_steps,
        )

    def expert_transition(self, env_state, ts):
        cfg = self.config
        pos, _, g, rot = self.tcp(env_state)
        ph, n = ts.phase, ts.phase_steps
        miss = K.gripper_angle_from_travel(self.radius, jnp) - 6.0
        missed = g < miss
        knot_g = self._grasp_point(env_state, self.knot)
        a_g = self._grasp_point(env_state, self.end_a, away_from=self.end_b)
        b_g = self._grasp_point(env_state, self.end_b, away_from=self.knot)
        knot_held = self.held_link(env_state, 1, self.knot)
        a_held = self.held_link(env_state, 0, self.end_a)
        up = jnp.array([0.0, 0.0, cfg.approach_dz])

        def arrived(arm, tgt, yaw, tol_xy=0.01, tol_z=0.02):
            r = K.euler_to_mat(jnp.stack([jnp.float32(np.pi), 0.0, yaw]), jnp)
            rot_err = jnp.linalg.norm(K.rotation_error(rot[arm], r, jnp))
            return (
                (jnp.linalg.norm(pos[arm, :2] - tgt[:2]) < tol_xy)
                & (jnp.abs(pos[arm, 2] - tgt[2]) < tol_z)
                & (rot_err < 0.1)
                & (g[arm] > cfg.rope_open_deg - 8.0)
            )

        xy = lambda arm, tgt: jnp.linalg.norm(pos[arm, :2] - tgt[:2])
        force_open, fired, hold_left = self.release_now(env_state, ts)
        nxt = ph
        # right picks up the knot
        nxt = jnp.where(
            (ph == R_APPROACH) & arrived(1, knot_g + up, self._grasp_yaw(env_state, self.knot)),
            R_DESCEND,
            nxt,
        )
        nxt = jnp.where(
            (ph == R_DESCEND)
            & ((jnp.linalg.norm(pos[1] - knot_g) < 0.006) | (n >= cfg.descend_timeout)),
            R_CLOSE,
            nxt,
        )
        nxt = jnp.where((ph == R_DESCEND) & (xy(1, knot_g) > 0.02), R_APPROACH, nxt)
        # after closing, go on only if the hand really holds its link (else open and approach again)
        nxt = jnp.where(
            (ph == R_CLOSE) & (n >= cfg.close_steps - 1),
            jnp.where(knot_held, R_LIFT, R_APPROACH),
            nxt,
        )
        lift_ok = knot_held & (pos[1, 2] > cfg.knot_lift_z - 0.015)
        nxt = jnp.where((ph == R_LIFT) & lift_ok, L_APPROACH, nxt)
        nxt = jnp.where(
            (ph == R_LIFT) & ~lift_ok & (missed[1] | (n >= cfg.lift_timeout)), R_APPROACH, nxt
        )
        # left grasps end A
        up_a = jnp.array([0.0, 0.0, cfg.approach_a_dz])
        nxt = jnp.where(
            (ph == L_APPROACH) & arrived(0, a_g + up_a, self._grasp_yaw(env_state, self.end_a)),
            L_DESCEND,
            nxt,
        )
        nxt = jnp.where(
            (ph == L_DESCEND)
            & ((jnp.linalg.norm(pos[0] - a_g) < 0.006) | (n >= cfg.descend_timeout)),
            L_CLOSE,
            nxt,
        )
        nxt = jnp.where((ph == L_DESCEND) & (xy(0, a_g) > 0.02), L_APPROACH, nxt)
        nxt = jnp.where(
            (ph == L_CLOSE) & (n >= cfg.close_steps - 1), jnp.where(a_held, L_PULL, L_APPROACH), nxt
        )
        # pull out until the programmed release fires (it is the expert's release too)
        nxt = jnp.where((ph == L_PULL) & force_open, R_RELEASE, nxt)
        nxt = jnp.where(
            (ph == L_PULL) & ~a_held & ~force_open, L_APPROACH, nxt
        )  # lost it: grasp again
        # right: open, rise, go to end B, grasp it (not before the release's hold is over)
        nxt = jnp.where(
            (ph == R_RELEASE) & (g[1] > cfg.rope_open_deg - 8.0) & (n >= 2), R_APPROACH_B, nxt
        )
        up_b = jnp.array([0.0, 0.0, cfg.approach_b_dz])
        nxt = jnp.where(
            (ph == R_APPROACH_B) & arrived(1, b_g + up_b, self._grasp_yaw(env_state, self.end_b)),
            R_DESCEND_B,
            nxt,
        )
        nxt = jnp.where(
            (ph == R_DESCEND_B)
            & ((jnp.linalg.norm(pos[1] - b_g) < 0.006) | (n >= cfg.descend_timeout))
            & ~force_open,
            R_CLOSE_B,
            nxt,
        )
        nxt = jnp.where((ph == R_DESCEND_B) & (xy(1, b_g) > 0.02), R_APPROACH_B, nxt)
        b_held = self.held_link(env_state, 1, self.end_b)
        # after the release the left hand re-grasps end A on its own if it lost it (a perturbation, the
        # rope's weight once the knot is let go) while the right goes on to end B; the right, holding end
        # B, waits for it: release_and_pick needs both ends held at once, and the stretch too.
        post = (ph >= R_RELEASE) & (ph < DONE)
        ls, ln = ts.memory[MEM_L_SUB].astype(jnp.int32), ts.memory[MEM_L_STEPS].astype(jnp.int32)
        nls = ls
        nls = jnp.where((ls == L_HOLD) & ~a_held, L_SUB_APPROACH, nls)
        nls = jnp.where(
            (ls == L_SUB_APPROACH) & arrived(0, a_g + up_a, self._grasp_yaw(env_state, self.end_a)),
            L_SUB_DESCEND,
            nls,
        )
        nls = jnp.where(
            (ls == L_SUB_DESCEND)
            & ((jnp.linalg.norm(pos[0] - a_g) < 0.006) | (ln >= cfg.descend_timeout)),
            L_SUB_CLOSE,
            nls,
        )
        nls = jnp.where((ls == L_SUB_DESCEND) & (xy(0, a_g) > 0.02), L_SUB_APPROACH, nls)
        nls = jnp.where(
            (ls == L_SUB_CLOSE) & (ln >= cfg.close_steps - 1),
            jnp.where(a_held, L_HOLD, L_SUB_APPROACH),
            nls,
        )
        nls = jnp.where(post, nls, L_HOLD)
        a_ok = a_held & (nls == L_HOLD)
        # the stretch waits until release_and_pick has COUNTED (held success_hold_steps, base.score_step):
        # stretching at once pulled end A out of the left hand before the hold in 6 of 32 layouts
        counted = ts.success[-1] if self.sub_range[1] == len(ALL_SUBTASKS) else jnp.bool_(True)
        nxt = jnp.where(
            (ph == R_CLOSE_B) & (n >= cfg.close_steps - 1),
            jnp.where(b_held, jnp.where(a_ok & counted, STRETCH, R_CLOSE_B), R_APPROACH_B),
            nxt,
        )
        nxt = jnp.where((ph == STRETCH) & (n >= STRETCH_STEPS - 1), DONE, nxt).astype(jnp.int32)

        mem = ts.memory
        mem = jnp.where((nxt == R_LIFT) & (ph == R_CLOSE), mem.at[MEM_R_HOLD].set(pos[1]), mem)
        mem = jnp.where(
            (nxt == STRETCH) & (ph == R_CLOSE_B),
            mem.at[MEM_STRETCH].set(
                jnp.stack([pos[0, 1] + cfg.stretch_dy, pos[1, 1] - cfg.stretch_dy])
            ),
            mem,
        )
        mem = (
            mem.at[MEM_FIRED]
            .set(fired.astype(jnp.float32))
            .at[MEM_HOLD_LEFT]
            .set(hold_left.astype(jnp.float32))
        )
        mem = mem.at[MEM_L_SUB].set(nls.astype(jnp.float32))
        mem = mem.at[MEM_L_STEPS].set(jnp.where(nls == ls, ln + 1, 0).astype(jnp.float32))
        return nxt, mem

    def expert(self, env_state, ts, key):
        del key
        cfg = self.config
        pos, _, _, _ = self.tcp(env_state)
        ph = ts.phase
        home = jnp.asarray(np.stack([C.HOME_TCP_POS[a] for a in C.ARMS]), jnp.float32)
        up = jnp.array([0.0, 0.0, cfg.approach_dz])
        knot_g = self._grasp_point(env_state, self.knot)
        a_g = self._grasp_point(env_state, self.end_a, away_from=self.end_b)
        b_g = self._grasp_point(env_state, self.end_b, away_from=self.knot)
        down = lambda yaw: jnp.stack([jnp.float32(np.pi), 0.0, yaw])
        k_eul, a_eul, b_eul = (
            down(self._grasp_yaw(env_state, x)) for x in (self.knot, self.end_a, self.end_b)
        )
        r_hold = ts.memory[MEM_R_HOLD]
        r_lift = jnp.concatenate([r_hold[:2], jnp.array([cfg.knot_lift_z])])
        pull = jnp.concatenate(
            [r_lift[:2] + jnp.array([0.0, cfg.pull_dy]), jnp.array([cfg.pull_z])]
        )
        r_rise = jnp.concatenate([pos[1, :2], jnp.array([cfg.knot_lift_z + cfg.release_dz])])
        st = ts.memory[MEM_STRETCH]
        l_st = jnp.stack([pos[0, 0], st[0], jnp.float32(cfg.stretch_z)])
        r_st = jnp.stack([pos[1, 0], st[1], jnp.float32(cfg.stretch_z)])

        sel = lambda *xs: jnp.select([ph == i for i in range(DONE)], list(xs[:DONE]), xs[DONE])
        # left: home until it goes for end A
        # the left keeps pulling end A out while the right goes for end B (keeps A away from the right's path)
        up_a = jnp.array([0.0, 0.0, cfg.approach_a_dz])
        l_pos = sel(
            home[0],
            home[0],
            home[0],
            home[0],
            a_g + up_a,
            a_g,
            a_g,
            pull,
            pull,
            pull,
            pull,
            pull,
            l_st,
            l_st,
        )
        l_e = jnp.asarray(C.HOME_EULER, jnp.float32)
        l_eul = sel(
            l_e, l_e, l_e, l_e, a_eul, a_eul, a_eul, a_eul, a_eul, a_eul, a_eul, a_eul, a_eul, a_eul
        )
        l_close = sel(*[jnp.float32(v) for v in (0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1)])
        # re-grasping a lost end A after the release (MEM_L_SUB): above it, down, close
        ls = ts.memory[MEM_L_SUB].astype(jnp.int32)
        regrasp = (ph >= R_RELEASE) & (ls != L_HOLD)
        l_pos = jnp.where(regrasp, jnp.where(ls == L_SUB_APPROACH, a_g + up_a, a_g), l_pos)
        l_close = jnp.where(regrasp, (ls == L_SUB_CLOSE).astype(jnp.float32), l_close)
        up_b = jnp.array([0.0, 0.0, cfg.approach_b_dz])
        r_pos = sel(
            knot_g + up,
            knot_g,
            knot_g,
            r_lift,
            r_lift,
            r_lift,
            r_lift,
            r_lift,
            r_rise,
            b_g + up_b,
            b_g,
            b_g,
            r_st,
            r_st,
        )
        r_eul = sel(
            k_eul,
            k_eul,
            k_eul,
            k_eul,
            k_eul,
            k_eul,
            k_eul,
            k_eul,
            k_eul,
            b_eul,
            b_eul,
            b_eul,
            b_eul,
            b_eul,
        )
        r_close = sel(*[jnp.float32(v) for v in (0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0, 1, 1, 1)])
        # the programmed release overrides the right hand's close (it is what the evaluation applies too)
        force_open, _, _ = self.release_now(env_state, ts)
        r_close = jnp.where(force_open, 0.0, r_close)
        close = jnp.stack([l_close, r_close])
        # open = the rope opening, except the left while it waits at home
        open_deg = jnp.stack(
            [
                jnp.where(ph < L_APPROACH, cfg.open_deg, cfg.rope_open_deg),
                jnp.float32(cfg.rope_open_deg),
            ]
        )
        grip = jnp.where(close > 0.5, C.GRIPPER_CLOSE_CMD_DEG, open_deg)
        descending = (ph == R_DESCEND) | (ph == R_DESCEND_B)
        # the left moves end A slowly from its grasp until the stretch (a 2.5 cm/step jerk right after
        # the release, when the whole rope's weight comes onto end A, shook it out of the pads)
        l_slow = (ph == L_DESCEND) | (
            (ph >= L_PULL) & (ph < STRETCH) & (~regrasp | (ls == L_SUB_DESCEND))
        )
        speed = jnp.stack(
            [
                jnp.where(l_slow, cfg.descend_speed, cfg.max_dpos),
                jnp.where(descending, cfg.descend_speed, cfg.max_dpos),
            ]
        )
        return self.move_action(
            env_state, jnp.stack([l_pos, r_pos]), jnp.stack([l_eul, r_eul]), grip, close, speed
        )

    def gaze_target(self, env_state, ts):
        """The knot link until it is picked up, then end A (grasp, pull-out), then end B."""
        ph = ts.phase
        knot, a, b = (self.link_pos(env_state, x) for x in (self.knot, self.end_a, self.end_b))
        return jnp.where(ph < L_APPROACH, knot, jnp.where(ph < R_RELEASE, a, b))
