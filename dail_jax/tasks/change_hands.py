"""ChangeHands (paper: bimanual): the left hand grasps a toy banana, stands it up, the right hand
takes it over, and flips it.

The banana (assets/change_hands.xml) is one free body of three capsules, long
axis = body +y; the +y end is the "stem" (dark tip). Angles below are between
the stem axis (body +y in the world) and world up.

Subtasks (instantaneous conditions on SIM STATE, latched by base.Task.update):
* ``grasp``: held by the left hand (both left pads touch the banana, or a capsule
  centre sits between the closed left pads) AND its lowest point is
  >= ``lift_height`` above the table.
* ``stand_up``: held by the left hand, lifted, and the stem axis within
  ``stand_deg`` (30 deg) of straight up.
* ``regrasp``: held by the right hand, NOT touched by the left hand (no left pad
  contact, not between the left pads), lifted.
* ``flip``: as ``regrasp`` and the stem axis at >= ``flip_deg`` (120 deg) from up,
  i.e. the stem end now points down: the banana has been turned over from its
  stand-up pose (which has the stem within 30 deg of up) by at least 90 deg.
  Using the absolute stem direction (not "rotated from where it was at
  stand-up") keeps the detector a function of the current state only.

Initial positions (uniform, seeded): banana middle at x in ``banana_x``, y in
``banana_y`` (the left half of the table), lying on its side on the table, the
stem pointing toward the right arm (-y) turned by a yaw in ``yaw_deg``; the
curve points toward or away from the robot (a fair coin: a roll of 0 or 180 deg
about its long axis). Arms at HOME_Q + uniform ``home_q_noise``.

Expert (phase machine, every target recomputed from the current banana pose):
left approaches above the middle capsule with its fingers across it (TCP y
along the stem axis), descends, closes, lifts to ``lift_z``, then rotates its
gripper by 90 deg about the finger axis (Euler (pi/2, 0, 0): gripper horizontal
pointing -y) while moving to ``handover``: the stem now points up. The right
hand comes from above with its fingers closing along world y (across the
banana's curve plane, so the bent stem capsule lies flat between the pads),
descends around the stem capsule and closes; the left opens and backs off along
+y; the right then turns the banana about its finger axis by ``flip_rot_deg``
(150 deg) and lifts it by ``flip_dz``. Recovery: a missed or lost left grasp
re-approaches; a missed right grasp re-approaches with the right hand; a
banana dropped onto the table restarts from the left approach. The arm not working (the right
before its approach, the left after its retreat) drifts about its home pose (``config.idle``,
``Task.idle_offset``), as a teleoperator's idle hand.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from dail_jax.sim import constants as C
from dail_jax.sim import kinematics as K
from dail_jax.tasks import base

CHANGE_HANDS_XML = os.path.join(C.ASSETS_DIR, "change_hands.xml")

(
    L_APPROACH,
    L_DESCEND,
    L_CLOSE,
    L_LIFT,
    L_STAND,
    R_APPROACH,
    R_DESCEND,
    R_CLOSE,
    L_RELEASE,
    L_RETREAT,
    R_FLIP,
    DONE,
) = range(12)
PHASE_NAMES = (
    "left_approach",
    "left_descend",
    "left_close",
    "left_lift",
    "left_stand",
    "right_approach",
    "right_descend",
    "right_close",
    "left_release",
    "left_retreat",
    "right_flip",
    "done",
)
CAPSULES = ("banana_mid", "banana_stem", "banana_tail")

STAND_EULER = (np.pi / 2, 0.0, 0.0)  # left TCP horizontal pointing -y, TCP y (the stem) up
RIGHT_YAW = np.pi / 2  # right TCP x (finger axis) along world +y


def default_config() -> ml_collections.ConfigDict:
    c = base.default_base_config()
    c.episode_steps = 190  # >= 2x the expert's median step the flip counts at (91, docs/TASKS.md)
    c.home_q_noise = 0.03
    # sampler (world frame): banana middle-capsule centre and the stem's yaw offset from -y
    c.banana_x = (0.40, 0.50)
    c.banana_y = (0.06, 0.16)
    c.yaw_deg = (-25.0, 25.0)
    c.random_roll = True  # curve toward or away from the robot
    # detectors
    c.lift_height = 0.03  # banana's lowest point above the table (m)
    c.stand_deg = 30.0  # stem axis within this of up
    c.flip_deg = 120.0  # stem axis at least this far from up
    # expert geometry
    c.approach_dz = 0.10  # left TCP above the middle capsule during approach
    c.grasp_z = 0.012  # left TCP height at the grasp: pad tips 2 mm above the table, banana centre 5.5 mm inside the pads (2.5 mm inside dropped it when stood up)
    c.lift_z = 0.14  # left TCP height before it turns the banana up
    c.handover = (0.45, 0.06, 0.24)  # left TCP while it holds the banana up
    c.right_approach_dz = 0.08  # right TCP above its grasp point during approach
    c.left_grasp_offset = (
        0.012  # left grasps the middle capsule this far from its centre toward the tail
    )
    c.right_grasp_dz = (
        0.032  # right TCP above the middle capsule's centre at the grasp (pad tips 2.2 cm
    )
    #                           above it, 1 cm clear of the left pads): the right pads cover the middle/stem
    #                           junction, so two capsules resist the banana turning in the grip while flipping
    c.retreat_dy = 0.12  # left backs off along +y after opening
    c.flip_rot_deg = 150.0  # right turns the banana by this about its finger axis
    c.flip_dz = 0.04  # and lifts it by this
    base.add_grasp_config(c)
    c.release_steps = 4
    c.stand_timeout = 30
    return c


class ChangeHands(base.Task):
    NAME = "change_hands"
    XML = CHANGE_HANDS_XML
    SUBTASKS = ("grasp", "stand_up", "regrasp", "flip")
    N_PARAMS = 0
    HAS_IDLE_ARM = True

    def __init__(self, config=None):
        super().__init__(config)
        m = self.mj_model
        self.caps = self.geom_ids(CAPSULES)
        self.radius = float(m.geom_size[self.caps[0], 0])
        self.half_len = np.asarray(
            m.geom_size[self.caps, 1], np.float32
        )  # (3,) capsule half lengths
        self.banana_body = self.body_id("banana")
        self.banana_obj = self.object_index("banana")
        # the body frame is not the middle capsule's centre in general; keep the offset (body frame)
        self.mid_offset = np.asarray(m.geom_pos[self.caps[0]], np.float32)
        self.stand_rot = K.euler_to_mat(np.asarray(STAND_EULER), np).astype(np.float32)

    # ------------------------------------------------------------- sampler
    def sample_init(self, key):
        cfg = self.config
        k_q, k_x, k_y, k_yaw, k_roll = jax.random.split(key, 5)
        x = jax.random.uniform(k_x, (), jnp.float32, *cfg.banana_x)
        y = jax.random.uniform(k_y, (), jnp.float32, *cfg.banana_y)
        # body +y = stem; yaw pi points it along -y
        yaw = np.pi + jnp.deg2rad(jax.random.uniform(k_yaw, (), jnp.float32, *cfg.yaw_deg))
        roll = jnp.where(cfg.random_roll & jax.random.bernoulli(k_roll), np.pi, 0.0)
        q_yaw = jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        q_roll = jnp.stack(
            [jnp.cos(roll / 2), 0.0, jnp.sin(roll / 2), 0.0]
        )  # about body y (the long axis)
        quat = _quat_mul(q_yaw, q_roll)
        # place so that the middle capsule's centre is at (x, y)
        rot = _quat_to_mat(quat)
        centre = jnp.stack([x, y, jnp.float32(self.radius + C.TABLE_Z + 1e-4)]) - rot @ jnp.asarray(
            self.mid_offset
        )
        row = jnp.concatenate([centre, quat])
        obj = jnp.asarray(self.default_object_qpos()).at[self.banana_obj].set(row)
        return self.make_init(k_q, obj)

    # ------------------------------------------------------------ geometry
    def stem_axis(self, env_state):
        """(3,) unit stem direction (body +y) in the world."""
        return env_state.data.xmat[self.banana_body][:, 1]

    def stem_angle_deg(self, env_state):
        """Angle between the stem axis and world up (0 = standing stem up, 180 = stem down)."""
        return jnp.rad2deg(jnp.arccos(jnp.clip(self.stem_axis(env_state)[2], -1.0, 1.0)))

    def capsule_centres(self, env_state):
        return env_state.data.geom_xpos[self.caps]  # (3, 3): mid, stem, tail

    def lowest_z(self, env_state):
        d = env_state.data
        axis = d.geom_xmat[self.caps][:, :, 2]  # (3, 3) capsule axes
        c = d.geom_xpos[self.caps]
        ends_z = jnp.stack(
            [
                c[:, 2] + jnp.asarray(self.half_len) * axis[:, 2],
                c[:, 2] - jnp.asarray(self.half_len) * axis[:, 2],
            ]
        )
        return jnp.min(ends_z) - self.radius

    def lifted(self, env_state):
        return self.lowest_z(env_state) - C.TABLE_Z >= self.config.lift_height

    def touching(self, env_state):
        """(2,) bool: any pad of arm i touches the banana, or a capsule centre is between its closed pads."""
        con = self.pad_contact(env_state, self.caps)
        return jnp.any(con, axis=-1) | self._between(env_state)

    def held(self, env_state):
        """(2,) bool: both pads of arm i touch the banana, or a capsule centre is between its closed pads."""
        con = self.pad_contact(env_state, self.caps)
        return jnp.all(con, axis=-1) | self._between(env_state)

    def _between(self, env_state):
        c = self.capsule_centres(env_state)
        return jnp.stack(
            [
                jnp.any(
                    jnp.stack(
                        [self.between_pads(env_state, a, c[k], self.radius) for k in range(3)]
                    )
                )
                for a in range(2)
            ]
        )

    # ----------------------------------------------------------- detectors
    def detect(self, env_state, ts):
        cfg = self.config
        held = self.held(env_state)
        touch = self.touching(env_state)
        lifted = self.lifted(env_state)
        ang = self.stem_angle_deg(env_state)
        right_only = held[1] & ~touch[0] & lifted
        return jnp.stack(
            [
                held[0] & lifted,
                held[0] & lifted & (ang <= cfg.stand_deg),
                right_only,
                right_only & (ang >= cfg.flip_deg),
            ]
        )

    def metrics(self, env_state, ts):
        out = super().metrics(env_state, ts)
        held = self.held(env_state)
        out.update(
            stem_angle_deg=self.stem_angle_deg(env_state),
            banana_lowest_z_m=self.lowest_z(env_state),
            held_left_at_end=held[0],
            held_right_at_end=held[1],
        )
        return out

    # -------------------------------------------------------------- expert
    def _targets(self, env_state):
        """Left grasp point/yaw and right grasp point from the current banana pose."""
        cfg = self.config
        c = self.capsule_centres(env_state)
        s = self.stem_axis(env_state)
        # TCP y = Rz(gamma) (0, -1, 0) must lie along the stem: gamma = azimuth(stem) + pi/2
        left_yaw = K.wrap_angle(jnp.arctan2(s[1], s[0]) + np.pi / 2, jnp)
        lp = c[0] - cfg.left_grasp_offset * s
        left_grasp = jnp.stack([lp[0], lp[1], jnp.float32(C.TABLE_Z + cfg.grasp_z)])
        right_grasp = jnp.concatenate([0.5 * (c[0, :2] + c[1, :2]), c[0, 2:3] + cfg.right_grasp_dz])
        return left_grasp, left_yaw, right_grasp

    def expert_transition(self, env_state, ts):
        cfg = self.config
        pos, _, g, rot = self.tcp(env_state)
        left_grasp, left_yaw, right_grasp = self._targets(env_state)
        held = self.held(env_state)
        lifted = self.lifted(env_state)
        ph, n = ts.phase, ts.phase_steps
        hand = jnp.asarray(cfg.handover, jnp.float32)
        miss_deg = K.gripper_angle_from_travel(self.radius, jnp) - 10.0
        missed = g < miss_deg  # fingers closed past the banana

        l_above = left_grasp + jnp.array([0.0, 0.0, cfg.approach_dz])
        l_xy = jnp.linalg.norm(pos[0, :2] - left_grasp[:2])
        r_above = right_grasp + jnp.array([0.0, 0.0, cfg.right_approach_dz])
        r_xy = jnp.linalg.norm(pos[1, :2] - right_grasp[:2])
        stand_err = jnp.linalg.norm(K.rotation_error(rot[0], jnp.asarray(self.stand_rot), jnp))
        r_rot = K.euler_to_mat(jnp.array([np.pi, 0.0, RIGHT_YAW]), jnp)
        r_rot_err = jnp.linalg.norm(K.rotation_error(rot[1], r_rot, jnp))
        l_rot = K.euler_to_mat(jnp.stack([jnp.float32(np.pi), 0.0, left_yaw]), jnp)
        l_rot_err = jnp.linalg.norm(K.rotation_error(rot[0], l_rot, jnp))

        nxt = ph
        nxt = jnp.where(
            (ph == L_APPROACH)
            & (l_xy < 0.01)
            & (jnp.abs(pos[0, 2] - l_above[2]) < 0.02)
            & (l_rot_err < 0.08)
            & (g[0] > cfg.open_deg - 10.0),
            L_DESCEND,
            nxt,
        )
        reached = jnp.linalg.norm(pos[0] - left_grasp) < 0.008
        nxt = jnp.where((ph == L_DESCEND) & (reached | (n >= cfg.descend_timeout)), L_CLOSE, nxt)
        nxt = jnp.where((ph == L_DESCEND) & (l_xy > 0.025), L_APPROACH, nxt)
        nxt = jnp.where(
            (ph == L_CLOSE) & (n >= cfg.close_steps - 1),
            jnp.where(missed[0], L_APPROACH, L_LIFT),
            nxt,
        )
        lift_ok = held[0] & (pos[0, 2] > cfg.lift_z - 0.02)
        nxt = jnp.where((ph == L_LIFT) & lift_ok, L_STAND, nxt)
        nxt = jnp.where(
            (ph == L_LIFT) & (missed[0] | (n >= cfg.lift_timeout)) & ~lift_ok, L_APPROACH, nxt
        )
        stood = (jnp.linalg.norm(pos[0] - hand) < 0.01) & (stand_err < 0.06) & held[0]
        nxt = jnp.where((ph == L_STAND) & stood, R_APPROACH, nxt)
        nxt = jnp.where(
            (ph == L_STAND) & (missed[0] | ((n >= cfg.stand_timeout) & ~held[0])), L_APPROACH, nxt
        )
        nxt = jnp.where(
            (ph == R_APPROACH)
            & (r_xy < 0.01)
            & (jnp.abs(pos[1, 2] - r_above[2]) < 0.02)
            & (r_rot_err < 0.08)
            & (g[1] > cfg.open_deg - 10.0),
            R_DESCEND,
            nxt,
        )
        r_reached = jnp.linalg.norm(pos[1] - right_grasp) < 0.008
        nxt = jnp.where((ph == R_DESCEND) & (r_reached | (n >= cfg.descend_timeout)), R_CLOSE, nxt)
        nxt = jnp.where((ph == R_DESCEND) & (r_xy > 0.025), R_APPROACH, nxt)
        nxt = jnp.where(
            (ph == R_CLOSE) & (n >= cfg.close_steps - 1),
            jnp.where(missed[1], R_APPROACH, L_RELEASE),
            nxt,
        )
        nxt = jnp.where(
            (ph == L_RELEASE) & (n >= cfg.release_steps - 1) & (g[0] > cfg.open_deg - 15.0),
            L_RETREAT,
            nxt,
        )
        nxt = jnp.where(
            (ph == L_RETREAT) & (pos[0, 1] > hand[1] + cfg.retreat_dy - 0.02), R_FLIP, nxt
        )
        flip_rot = self._flip_rot()
        flipped = jnp.linalg.norm(K.rotation_error(rot[1], flip_rot, jnp)) < 0.08
        nxt = jnp.where(
            (ph == R_FLIP) & flipped & (self.stem_angle_deg(env_state) >= cfg.flip_deg), DONE, nxt
        )
        # dropped on the table (no hand on it) after the left grasp: start over
        dropped = (
            (ph >= L_STAND)
            & (ph < DONE)
            & ~held[0]
            & ~held[1]
            & ~lifted
            & (self.lowest_z(env_state) < 0.01)
        )
        nxt = jnp.where(dropped, L_APPROACH, nxt).astype(jnp.int32)
        # memory[0:3] = right TCP where it closed (the flip pivots there); [3] = restarts
        mem = ts.memory
        mem = jnp.where((nxt == L_RELEASE) & (ph == R_CLOSE), mem.at[0:3].set(pos[1]), mem)
        mem = jnp.where(dropped, mem.at[3].add(1.0), mem)
        return nxt, mem

    def _flip_rot(self):
        a = np.pi + np.deg2rad(self.config.flip_rot_deg)
        return jnp.asarray(K.euler_to_mat(np.array([a, 0.0, RIGHT_YAW]), np), jnp.float32)

    def expert(self, env_state, ts, key):
        del key  # deterministic; noise is injected by the rollout
        cfg = self.config
        pos, eul, _, _ = self.tcp(env_state)
        left_grasp, left_yaw, right_grasp = self._targets(env_state)
        ph = ts.phase
        hand = jnp.asarray(cfg.handover, jnp.float32)
        home = jnp.asarray(np.stack([C.HOME_TCP_POS[a] for a in C.ARMS]), jnp.float32)
        home_eul = jnp.asarray(C.HOME_EULER, jnp.float32)
        stand_eul = jnp.asarray(STAND_EULER, jnp.float32)
        l_down = jnp.stack([jnp.float32(np.pi), 0.0, left_yaw])
        r_down = jnp.array([np.pi, 0.0, RIGHT_YAW], jnp.float32)
        flip_eul = jnp.array([np.pi + np.deg2rad(cfg.flip_rot_deg), 0.0, RIGHT_YAW], jnp.float32)
        l_above = left_grasp + jnp.array([0.0, 0.0, cfg.approach_dz])
        lift = jnp.concatenate([pos[0, :2], jnp.array([cfg.lift_z])])
        r_above = right_grasp + jnp.array([0.0, 0.0, cfg.right_approach_dz])
        retreat = hand + jnp.array([0.0, cfg.retreat_dy, 0.0])
        flip_pos = ts.memory[0:3] + jnp.array([0.0, 0.0, cfg.flip_dz])

        # phase -> (left pos, left euler, left close), (right pos, right euler, right close)
        sel = lambda *xs: jnp.select([ph == i for i in range(DONE)], list(xs[:DONE]), xs[DONE])
        l_pos = sel(
            l_above,
            left_grasp,
            left_grasp,
            lift,
            hand,
            hand,
            hand,
            hand,
            hand,
            retreat,
            home[0],
            home[0],
        )
        l_eul = sel(
            l_down,
            l_down,
            l_down,
            jnp.array([np.pi, 0.0, 0.0], jnp.float32),
            stand_eul,
            stand_eul,
            stand_eul,
            stand_eul,
            stand_eul,
            stand_eul,
            home_eul,
            home_eul,
        )
        l_close = sel(*[jnp.float32(v) for v in (0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0)])
        r_pos = sel(
            home[1],
            home[1],
            home[1],
            home[1],
            home[1],
            r_above,
            right_grasp,
            right_grasp,
            right_grasp,
            right_grasp,
            flip_pos,
            flip_pos,
        )
        r_eul = sel(
            home_eul,
            home_eul,
            home_eul,
            home_eul,
            home_eul,
            r_down,
            r_down,
            r_down,
            r_down,
            r_down,
            flip_eul,
            flip_eul,
        )
        r_close = sel(*[jnp.float32(v) for v in (0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1)])
        # while the right hand holds, it stays where it closed (not on the moving capsule centre)
        r_hold = ts.memory[0:3]
        r_pos = jnp.where((ph == L_RELEASE) | (ph == L_RETREAT), r_hold, r_pos)
        # the arm not working (the right before its approach, the left after its retreat) drifts
        # about home like a resting hand (config.idle)
        idle = jnp.stack([ph >= R_FLIP, ph < R_APPROACH])
        idle_dp, idle_de = self.idle_offset(ts)
        tgt = jnp.stack([l_pos, r_pos]) + jnp.where(idle[:, None], idle_dp, 0.0)
        tgt_eul = jnp.stack([l_eul, r_eul]) + jnp.where(idle[:, None], idle_de, 0.0)
        close = jnp.stack([l_close, r_close])
        grip = jnp.where(close > 0.5, C.GRIPPER_CLOSE_CMD_DEG, cfg.open_deg)
        speed = jnp.stack(
            [
                jnp.where(ph == L_DESCEND, cfg.descend_speed, cfg.max_dpos),
                jnp.where(ph == R_DESCEND, cfg.descend_speed, cfg.max_dpos),
            ]
        )
        speed = jnp.where(idle, cfg.idle.max_dpos, speed)
        rot_speed = jnp.where(idle, cfg.idle.max_drot, cfg.max_drot)
        return self.move_action(env_state, tgt, tgt_eul, grip, close, speed, rot_speed)

    def idle_arms(self, env_state, ts):
        """The right arm waits at home until the banana stands up in the left hand (the evaluator's
        partner does not take the left arm after the hand-over: it is still at the banana)."""
        del env_state
        sub = self.current_subtask(ts)
        idle = jnp.stack([jnp.zeros((), bool), (sub >= 0) & (sub <= 1)])
        home = jnp.asarray(np.stack([C.HOME_TCP_POS[a] for a in C.ARMS]), jnp.float32)
        return idle, jnp.zeros((2,), bool), home

    def gaze_target(self, env_state, ts):
        """The left grasp point (middle capsule) through grasp and stand-up, the right grasp point
        (the middle/stem junction) during the regrasp, the banana's centre while it is flipped and after."""
        c = self.capsule_centres(env_state)
        centre = env_state.data.xpos[self.banana_body]
        sub = self.current_subtask(ts)
        junction = 0.5 * (c[0] + c[1])
        return jnp.where((sub >= 0) & (sub <= 1), c[0], jnp.where(sub == 2, junction, centre))


def _quat_mul(a, b):
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _quat_to_mat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )
