"""Pick (paper: uncoordinated): the left arm picks up the apple, then the right arm the orange.

Subtasks ``apple``, ``orange``: the object's lowest point is >= ``lift_height``
(5 cm) above the table AND it is held by that arm's fingers (contact with both
pads, or geometrically between the closed pads).

Initial positions (uniform, seeded; docs/TASKS.md): apple centre x in
``x_range``, y in ``apple_y``; orange x in ``x_range``, y in ``orange_y``
(left half y > 0, right half y < 0), resting on the table; random yaw.

Expert (per arm, left first): approach above the object, descend to the grasp
height, close (the gripper command goes to 5 deg) and wait, lift, hold. The arm
not working (the right one at home while the left picks, the left one holding
the apple while the right picks) drifts around a per-episode offset of its
hold pose (``config.idle``, ``Task.idle_offset``), as a teleoperator's idle hand. Every
target is recomputed from the current object pose; a missed grasp (fingers
closed past the object, or no hold after lifting) re-opens and approaches again.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from dail_jax.sim import constants as C
from dail_jax.sim import kinematics as K
from dail_jax.tasks import base

# Phases: 4 per arm (left 0-3, right 4-7), then DONE.
APPROACH, DESCEND, CLOSE, LIFT = range(4)
DONE = 8
PHASE_NAMES = (
    "left_approach",
    "left_descend",
    "left_close",
    "left_lift",
    "right_approach",
    "right_descend",
    "right_close",
    "right_lift",
    "done",
)


def default_config() -> ml_collections.ConfigDict:
    c = base.default_base_config()
    c.episode_steps = 110  # >= 2x the expert's median step the orange counts at (53, docs/TASKS.md)
    # sampler (world frame, metres)
    c.x_range = (0.38, 0.52)
    c.apple_y = (0.06, 0.20)
    c.orange_y = (-0.20, -0.06)
    c.home_q_noise = 0.03
    # detectors
    c.lift_height = 0.05  # object's lowest point above the table
    # expert geometry
    c.approach_dz = 0.10  # TCP above the object centre during approach
    c.grasp_dz = (
        -0.015
    )  # TCP relative to the object centre at grasp (pad tips 2.5 cm below the centre)
    c.min_tcp_z = 0.012  # keep pad tips (1 cm below the TCP) off the table
    c.lift_z = 0.20  # TCP height after lifting
    base.add_grasp_config(c, lift_timeout=25)
    c.descend_xy_tol = (
        0.012  # descent pauses (holds z) while the TCP is further than this off the object
    )
    c.abort_xy = 0.04  # ... and restarts the approach beyond this
    c.binary_gripper = True  # open = open_deg, close = 5 deg; the action's dg is not applied
    return c


class Pick(base.Task):
    NAME = "pick"
    XML = C.PICK_XML
    SUBTASKS = ("apple", "orange")
    N_PARAMS = 0
    HAS_IDLE_ARM = True
    OBJECTS = ("apple", "orange")  # object of arm 0 (left), arm 1 (right)

    def __init__(self, config=None):
        super().__init__(config)
        self.obj_geoms = self.geom_ids(self.OBJECTS)
        self.obj_radius = np.asarray(self.mj_model.geom_size[self.obj_geoms, 0], np.float32)
        self.obj_index = np.array([self.object_index(n) for n in self.OBJECTS], np.int32)

    # ------------------------------------------------------------- sampler
    def sample_init(self, key):
        cfg = self.config
        k_q, k_a, k_o, k_yaw = jax.random.split(key, 4)
        u = lambda k, lo_hi: jax.random.uniform(k, (), jnp.float32, lo_hi[0], lo_hi[1])
        ka = jax.random.split(k_a)
        ko = jax.random.split(k_o)
        xy = jnp.stack(
            [
                jnp.stack([u(ka[0], cfg.x_range), u(ka[1], cfg.apple_y)]),
                jnp.stack([u(ko[0], cfg.x_range), u(ko[1], cfg.orange_y)]),
            ]
        )
        yaw = jax.random.uniform(k_yaw, (2,), jnp.float32, -np.pi, np.pi)
        quat = base.yaw_quat(yaw)
        obj = jnp.asarray(self.default_object_qpos())
        z = jnp.asarray(self.obj_radius) + C.TABLE_Z + 1e-4
        rows = jnp.concatenate([xy, z[:, None], quat], -1)
        obj = obj.at[self.obj_index].set(rows)
        return self.make_init(k_q, obj)

    # ----------------------------------------------------------- detectors
    def obj_pos(self, env_state):
        return env_state.data.geom_xpos[self.obj_geoms]  # (2, 3)

    def held(self, env_state):
        """(2,) bool: arm i holds its object (both pads touching, or between the closed pads)."""
        c = self.pad_contact(env_state, self.obj_geoms)  # (2 arms, 2 pads) touching either object
        # per-arm contact must be with that arm's own object
        own = jnp.stack(
            [self.pad_contact(env_state, self.obj_geoms[i : i + 1])[i] for i in range(2)]
        )
        del c
        p = self.obj_pos(env_state)
        geo = jnp.stack(
            [self.between_pads(env_state, i, p[i], self.obj_radius[i]) for i in range(2)]
        )
        return jnp.all(own, axis=-1) | geo

    def lifted(self, env_state):
        p = self.obj_pos(env_state)
        return p[:, 2] - jnp.asarray(self.obj_radius) - C.TABLE_Z >= self.config.lift_height

    def detect(self, env_state, ts):
        return self.lifted(env_state) & self.held(env_state)

    def metrics(self, env_state, ts):
        out = super().metrics(env_state, ts)
        p = self.obj_pos(env_state)
        h = self.held(env_state)
        for i, n in enumerate(self.OBJECTS):
            out[f"{n}_height_m"] = p[i, 2] - self.obj_radius[i] - C.TABLE_Z
            out[f"{n}_held_at_end"] = h[i]
        return out

    # -------------------------------------------------------------- expert
    def _grasp_targets(self, env_state):
        cfg = self.config
        p = self.obj_pos(env_state)
        above = p + jnp.array([0.0, 0.0, cfg.approach_dz])
        grasp = p.at[:, 2].set(jnp.maximum(p[:, 2] + cfg.grasp_dz, C.TABLE_Z + cfg.min_tcp_z))
        return above, grasp

    def expert_transition(self, env_state, ts):
        cfg = self.config
        pos, _, g, _ = self.tcp(env_state)
        above, grasp = self._grasp_targets(env_state)
        held = self.held(env_state)
        lifted = self.lifted(env_state)
        arm = jnp.minimum(ts.phase // 4, 1)
        sub = ts.phase % 4
        a_pos, a_g = pos[arm], g[arm]
        xy_err = jnp.linalg.norm(a_pos[:2] - grasp[arm, :2])
        miss_deg = K.gripper_angle_from_travel(jnp.asarray(self.obj_radius)[arm], jnp) - 12.0
        missed = a_g < miss_deg  # fingers closed past where the object should be

        nxt = sub
        # over the object, open, at or below the approach height: descend. The expert's own
        # approach gets there at the approach height; a hand brought lower by a policy (DAgger,
        # the trace) is told to descend from where it is, not to climb back first.
        nxt = jnp.where(
            (sub == APPROACH)
            & (xy_err < 0.01)
            & (a_pos[2] - above[arm, 2] < 0.02)
            & (a_g > cfg.open_deg - 10.0),
            DESCEND,
            nxt,
        )
        reached = jnp.linalg.norm(a_pos - grasp[arm]) < 0.008
        nxt = jnp.where(
            (sub == DESCEND) & (reached | (ts.phase_steps >= cfg.descend_timeout)), CLOSE, nxt
        )
        nxt = jnp.where((sub == DESCEND) & (xy_err > cfg.abort_xy), APPROACH, nxt)
        # Asked at a state it did not drive to (DAgger, the trace), the phase follows what the world
        # shows: a hand already at the grasp point closes, and one whose closing fingers already
        # hold the object lifts (its own approach and descent keep the gripper open: never here).
        nxt = jnp.where((sub == APPROACH) & reached, CLOSE, nxt)
        grasped = held[arm] & (a_g < cfg.open_deg - 10.0)
        nxt = jnp.where((sub <= DESCEND) & grasped, LIFT, nxt)
        nxt = jnp.where((sub == CLOSE) & (ts.phase_steps >= cfg.close_steps - 1), LIFT, nxt)
        nxt = jnp.where(
            (sub == CLOSE) & missed & (ts.phase_steps >= cfg.close_steps - 1), APPROACH, nxt
        )
        lift_done = held[arm] & lifted[arm] & (a_pos[2] > cfg.lift_z - 0.03)
        lift_fail = (missed | (ts.phase_steps >= cfg.lift_timeout)) & ~lift_done
        nxt = jnp.where((sub == LIFT) & lift_fail, APPROACH, nxt)
        phase = arm * 4 + nxt
        # the object held at the lift height ends the arm's phases whichever phase it is in (its own
        # lift gets there only from LIFT; a policy's grasp from any)
        phase = jnp.where(lift_done, (arm + 1) * 4, phase)
        phase = jnp.where(ts.phase >= DONE, DONE, phase)
        # a dropped object (was lifted before, now neither held nor lifted) is picked up again
        dropped = ts.achieved & ~held & ~lifted
        phase = jnp.where((ts.phase >= 4) & dropped[0], 0, phase)
        phase = jnp.where((ts.phase >= DONE) & dropped[1] & ~dropped[0], 4, phase).astype(jnp.int32)
        # memory[2a:2a+2] = xy where arm a closed (the hold target after lifting); [4+a] = retries.
        mem = ts.memory
        # LIFT entered (from CLOSE; asked at a policy's grasp, from any phase)
        entering_lift = (phase % 4 == LIFT) & (ts.phase % 4 != LIFT) & (phase < DONE)
        lifted_elsewhere = (
            lift_done & (sub != LIFT) & (ts.phase < DONE)
        )  # no LIFT entered: hold here
        mem = jnp.where(
            entering_lift | lifted_elsewhere,
            jax.lax.dynamic_update_slice(mem, a_pos[:2], (2 * arm,)),
            mem,
        )
        retry = (phase % 4 == APPROACH) & (sub != APPROACH) & (phase // 4 == arm) & (phase < DONE)
        mem = jnp.where(retry, mem.at[4 + arm].add(1.0), mem)
        return phase, mem

    def expert(self, env_state, ts, key):
        del key  # deterministic expert; noise is injected by the rollout
        cfg = self.config
        pos, _, _, _ = self.tcp(env_state)
        above, grasp = self._grasp_targets(env_state)
        home = jnp.asarray(np.stack([C.HOME_TCP_POS[a] for a in C.ARMS]), jnp.float32)
        arm = ts.phase // 4  # 0, 1, or 2 (done)
        sub = ts.phase % 4
        idle_dp, idle_de = self.idle_offset(ts)  # the arm not working drifts like a resting hand
        eul0 = jnp.asarray(C.HOME_EULER, jnp.float32)
        tgts, euls, grips, closes, speeds, rot_speeds = [], [], [], [], [], []
        for i in range(2):
            active = arm == i
            hold_xy = ts.memory[2 * i : 2 * i + 2]
            hold = jnp.concatenate([hold_xy, jnp.array([cfg.lift_z])])
            off = jnp.linalg.norm(pos[i, :2] - grasp[i, :2]) > cfg.descend_xy_tol
            descend = jnp.where(
                off, grasp[i].at[2].set(jnp.maximum(pos[i, 2], grasp[i, 2])), grasp[i]
            )
            t_active = jnp.select(
                [sub == APPROACH, sub == DESCEND, sub == CLOSE], [above[i], descend, grasp[i]], hold
            )
            c_active = (sub == CLOSE) | (sub == LIFT)
            finished = (arm > i) | ts.achieved[
                i
            ]  # done with its object (keeps holding while the other re-picks)
            tgt = jnp.where(active, t_active, jnp.where(finished, hold, home[i]) + idle_dp[i])
            close = jnp.where(active, c_active, finished)
            speed = jnp.where(
                active,
                jnp.where(sub == DESCEND, cfg.descend_speed, cfg.max_dpos),
                cfg.idle.max_dpos,
            )
            rot_speeds.append(jnp.where(active, cfg.max_drot, cfg.idle.max_drot))
            tgts.append(tgt)
            closes.append(close)
            speeds.append(speed)
            # an arm holding its fruit does not tilt: the two-pad grasp of a sphere slips when tilted
            euls.append(jnp.where(active | finished, eul0, eul0 + idle_de[i]))
            grips.append(jnp.where(close, C.GRIPPER_CLOSE_CMD_DEG, cfg.open_deg))
        return self.move_action(
            env_state,
            jnp.stack(tgts),
            jnp.stack(euls),
            jnp.stack(grips),
            jnp.stack(closes).astype(jnp.float32),
            jnp.stack(speeds),
            jnp.stack(rot_speeds),
        )

    def idle_arms(self, env_state, ts):
        """The left arm works until the apple has been lifted in its hand (latched), then the right:
        the right arm waits at home before, the left holds the apple at the lift height after."""
        pos, _, _, _ = self.tcp(env_state)
        working = ts.achieved[0].astype(jnp.int32)
        idle = jnp.arange(2) != working
        holding = idle & ts.achieved
        home = jnp.asarray(np.stack([C.HOME_TCP_POS[a] for a in C.ARMS]), jnp.float32)
        hold = jnp.concatenate([pos[:, :2], jnp.full((2, 1), self.config.lift_z, jnp.float32)], -1)
        return idle, holding, jnp.where(holding[:, None], hold, home)

    def noise_mask(self, env_state, ts):
        """No perturbation of an arm holding its lifted object: in MJX the two-pad grasp of a sphere
        drops it on a jerk (measured: 1-2 of 4 apples dropped at noise prob 0.08), which teaches no recovery."""
        return (~(self.held(env_state) & self.lifted(env_state))).astype(jnp.float32)

    def gaze_target(self, env_state, ts):
        p = self.obj_pos(env_state)
        return jnp.where(ts.achieved[0], p[1], p[0])
