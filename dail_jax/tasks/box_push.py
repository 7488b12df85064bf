"""BoxPush (paper: bimanual / goal-coordinated): both arms get behind a box, then push it to a goal pose.

Subtasks:
* ``set``: both arms' pad tips are behind the box's near (-x) face, within its
  width, below its top and within ``set_depth`` of the face (box frame).
* ``push``: the box pose is within the success thresholds of the goal:
  orientation error <= ``success_deg`` and both far-edge top corners within
  ``success_mm`` of their goal positions.

Metrics (paper Table: BoxPush errors): orientation error (deg) and the
Euclidean errors (mm) of the top-left and top-right corners to their goal
positions. "Top" = the box's top face; "left/right" as seen by the head camera
(left = +y); the corners are those of the far (+x, goal-side) top edge.

Initial box pose (uniform, seeded): centre x in ``box_x``, y in ``box_y``, yaw in
``box_yaw_deg``. Goal: fixed pose (``goal`` = x, y, yaw) whose far edge is the
green line drawn in assets/box_push.xml.

Expert: each arm moves above a point behind the box (``behind`` + ``contact_dy``
either side of the centre, box frame), descends to the push height with the
gripper closed, then pushes, closing the loop on the box pose every control
step: from the current lateral and yaw errors (goal frame) it sets a desired
heading toward the goal line (pure pursuit, at most ``max_heading_deg``), a
turn rate that removes the heading error (the two pads are steered
differentially: each moves by the rigid-body displacement of its contact point)
and a forward speed that slows down near the goal and while the box still has
to turn; both pads also move sideways against the lateral error (``drag_gain``,
at most ``drag_ratio`` of the forward motion), so pad friction shifts the
sliding box without turning it. Targets are recomputed from the current box pose.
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

BOX_PUSH_XML = os.path.join(C.ASSETS_DIR, "box_push.xml")

APPROACH, DESCEND, PUSH, HOLD = range(4)
PHASE_NAMES = ("approach", "descend", "push", "hold")


def default_config() -> ml_collections.ConfigDict:
    c = base.default_base_config()
    c.episode_steps = 80  # >= 2x the expert's median step the push counts at (docs/TASKS.md)
    c.home_q_noise = 0.03
    # sampler: box centre (m) and yaw (deg)
    c.box_x = (0.37, 0.42)
    c.box_y = (-0.03, 0.03)
    c.box_yaw_deg = (-12.0, 12.0)
    # goal pose (x, y, yaw deg): the far edge sits on the goal line of assets/box_push.xml
    c.goal = (0.56, 0.0, 0.0)
    # success thresholds of the push subtask (options)
    c.success_deg = 5.0
    c.success_mm = 25.0
    # set detector: pad tips at most this far behind the near face (m)
    c.set_depth = 0.06
    # expert geometry
    c.contact_dy = 0.09  # pad contact points either side of the box centre (box frame)
    c.behind = 0.026  # TCP behind the near face during approach/descend (m)
    c.approach_z = 0.15
    c.push_z = 0.03  # TCP height while pushing (pad tips 1 cm lower)
    c.push_speed = 0.01  # m per control step (box translation)
    c.push_gain = (
        0.3  # translation per step = min(push_speed, push_gain * (distance to goal - stop_short))
    )
    c.stop_short = 0.005  # m: the box slides a little after the last push
    c.lateral_gain = (
        1.5  # heading toward the goal line: atan(lateral_gain * lateral / max(along, lookahead))
    )
    c.lookahead = 0.06  # m
    c.steer_fade = 0.06  # m before the goal the steering fades out (arrive straight)
    c.max_heading_deg = 12.0
    c.turn_first_deg = 10.0  # forward speed falls linearly to 0 at this heading error
    c.yaw_gain = 0.5  # turn per step = -yaw_gain * yaw error (rad), clipped to max_turn
    c.max_turn = 0.05  # rad per step
    c.turn_fade = 0.015  # m before the goal the turn rate starts to fall ...
    c.min_turn_scale = 0.3  # ... to this fraction at the goal
    c.drag_gain = (
        1.0  # lateral pad motion per step = -drag_gain * lateral error (world, goal frame) ...
    )
    c.drag_ratio = 0.6  # ... at most this fraction of the forward pad motion (pad-box friction 0.6)
    c.press = 0.004  # how far past the current face the pad target sits (keeps contact)
    c.retreat = 0.02  # after the push the pads back off this far from the face
    # impratio 1 (the XML's): at 10 (Pick's grasp setting) the first push contact launched the box.
    c.impratio = 1.0
    c.hold_steps = 3
    return c


def _yaw_from_quat(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class BoxPush(base.Task):
    NAME = "box_push"
    XML = BOX_PUSH_XML
    SUBTASKS = ("set", "push")
    N_PARAMS = 3  # goal x, y, yaw (rad)

    def __init__(self, config=None):
        super().__init__(config)
        m = self.mj_model
        self.box_geom = self.geom_id("box")
        self.box_body = self.body_id("box")
        self.box_half = np.asarray(m.geom_size[self.box_geom], np.float32)  # (hx, hy, hz)
        self.box_obj = self.object_index("box")
        line = self.geom_id("goal_line")
        gx = float(self.config.goal[0])
        if abs(float(m.geom_pos[line][0]) - (gx + float(self.box_half[0]))) > 1e-6:
            raise ValueError(
                f"config.goal x {gx} does not put the box's far edge on the goal line of {self.XML}"
            )

    # ------------------------------------------------------------- sampler
    def sample_init(self, key):
        cfg = self.config
        k_q, k_x, k_y, k_yaw = jax.random.split(key, 4)
        x = jax.random.uniform(k_x, (), jnp.float32, *cfg.box_x)
        y = jax.random.uniform(k_y, (), jnp.float32, *cfg.box_y)
        yaw = jnp.deg2rad(jax.random.uniform(k_yaw, (), jnp.float32, *cfg.box_yaw_deg))
        obj = jnp.asarray(self.default_object_qpos())
        row = jnp.concatenate(
            [
                jnp.stack([x, y, jnp.float32(self.box_half[2] + C.TABLE_Z + 1e-4)]),
                base.yaw_quat(yaw),
            ]
        )
        obj = obj.at[self.box_obj].set(row)
        g = jnp.asarray(cfg.goal, jnp.float32)
        return self.make_init(k_q, obj, params=jnp.stack([g[0], g[1], jnp.deg2rad(g[2])]))

    # ------------------------------------------------------------ geometry
    def box_pose(self, env_state):
        """Centre (3,), yaw (rad) from the free joint."""
        q = env_state.data.qpos[self.env.object_qadr[self.box_obj] + np.arange(7)]
        return q[:3], _yaw_from_quat(q[3:7])

    def _frame(self, yaw):
        u = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])  # box forward (+x at yaw 0)
        w = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw)])  # box left
        return u, w

    def corners(self, centre_xy, yaw):
        """Far-edge top corners [top-left (+y side), top-right] (2, 3) of a box pose."""
        hx, hy, hz = self.box_half
        u, w = self._frame(yaw)
        z = jnp.float32(C.TABLE_Z + 2 * hz)
        left = centre_xy + hx * u + hy * w
        right = centre_xy + hx * u - hy * w
        return jnp.stack([jnp.append(left, z), jnp.append(right, z)])

    def errors(self, env_state, ts):
        """(orientation error deg, top-left corner error mm, top-right corner error mm)."""
        c, yaw = self.box_pose(env_state)
        gxy, gyaw = ts.params[:2], ts.params[2]
        ori = jnp.abs(K.wrap_angle(yaw - gyaw, jnp))
        cur = self.corners(c[:2], yaw)
        cur = cur.at[:, 2].set(
            c[2] + self.box_half[2]
        )  # actual top height (box may tilt/lift slightly)
        goal = self.corners(gxy, gyaw)
        err = jnp.linalg.norm(cur - goal, axis=-1) * 1000.0
        return jnp.rad2deg(ori), err[0], err[1]

    def tips(self, env_state):
        """Pad tip centres (2, 3): 1 cm below each TCP along its z axis."""
        pos, _, _, rot = self.tcp(env_state)
        return pos + 0.01 * rot[:, :, 2]

    # ----------------------------------------------------------- detectors
    def set_flags(self, env_state):
        cfg = self.config
        c, yaw = self.box_pose(env_state)
        u, w = self._frame(yaw)
        hx, hy, hz = self.box_half
        t = self.tips(env_state)
        rel = t[:, :2] - c[:2]
        lx = rel @ u
        ly = rel @ w
        return (
            (lx < -hx)
            & (lx > -hx - cfg.set_depth)
            & (jnp.abs(ly) < hy)
            & (t[:, 2] < C.TABLE_Z + 2 * hz)
        )

    def detect(self, env_state, ts):
        cfg = self.config
        ori, e_l, e_r = self.errors(env_state, ts)
        pushed = (ori <= cfg.success_deg) & (e_l <= cfg.success_mm) & (e_r <= cfg.success_mm)
        return jnp.stack([jnp.all(self.set_flags(env_state)), pushed])

    def metrics(self, env_state, ts):
        out = super().metrics(env_state, ts)
        ori, e_l, e_r = self.errors(env_state, ts)
        out.update(orientation_error_deg=ori, top_left_error_mm=e_l, top_right_error_mm=e_r)
        return out

    # -------------------------------------------------------------- expert
    def _contact_points(self, centre_xy, yaw, back):
        """Per arm (left +dy, right -dy) xy points `back` metres behind the near face."""
        cfg = self.config
        u, w = self._frame(yaw)
        base_pt = centre_xy - (self.box_half[0] + back) * u
        return jnp.stack([base_pt + cfg.contact_dy * w, base_pt - cfg.contact_dy * w])

    def expert_transition(self, env_state, ts):
        cfg = self.config
        pos, _, _, _ = self.tcp(env_state)
        c, yaw = self.box_pose(env_state)
        behind = self._contact_points(c[:2], yaw, cfg.behind)
        xy_err = jnp.linalg.norm(pos[:, :2] - behind, axis=-1).max()
        ph = ts.phase
        nxt = ph
        nxt = jnp.where(
            (ph == APPROACH)
            & (xy_err < 0.012)
            & (jnp.abs(pos[:, 2] - cfg.approach_z).max() < 0.02),
            DESCEND,
            nxt,
        )
        nxt = jnp.where(
            (ph == DESCEND) & (jnp.abs(pos[:, 2] - cfg.push_z).max() < 0.008) & (xy_err < 0.015),
            PUSH,
            nxt,
        )
        nxt = jnp.where((ph == DESCEND) & (xy_err > 0.03), APPROACH, nxt)
        ori, e_l, e_r = self.errors(env_state, ts)
        reached = (ori <= 0.5 * cfg.success_deg) & (jnp.maximum(e_l, e_r) <= 0.5 * cfg.success_mm)
        nxt = jnp.where((ph == PUSH) & reached, HOLD, nxt)
        # lost the box (tips far from their contact points): lift and set again
        lost = (
            jnp.linalg.norm(
                self.tips(env_state)[:, :2] - self._contact_points(c[:2], yaw, 0.0), axis=-1
            ).max()
            > 0.06
        )
        nxt = jnp.where((ph == PUSH) & lost, APPROACH, nxt)
        return nxt.astype(jnp.int32), ts.memory

    def expert(self, env_state, ts, key):
        del key
        cfg = self.config
        pos, _, _, _ = self.tcp(env_state)
        c, yaw = self.box_pose(env_state)
        behind = self._contact_points(c[:2], yaw, cfg.behind)
        ph = ts.phase
        # push: the pads push along the box's own forward axis u (a pushed box mostly moves along the
        # normal of the pushed face), so a lateral error is removed by steering: the desired heading
        # turns toward the goal line like pure pursuit, the turn rate removes the heading error by
        # pushing harder on one side, and the speed drops near the goal. Steering alone (headings up
        # to 20 deg) left 2-4 cm lateral errors at the largest sampled yaws (turning the box shifts
        # it sideways); the sideways pad drag below removes most of that while the box slides.
        pad_back = 0.016 + 0.004  # pad thickness + closed half gap: TCP axis to the front pad face
        u, _ = self._frame(yaw)
        ug, wg = self._frame(ts.params[2])
        rel = c[:2] - ts.params[:2]
        along = -(rel @ ug)  # distance still to go (m)
        lateral = rel @ wg  # + = left of the goal
        v = jnp.clip(cfg.push_gain * (along - cfg.stop_short), 0.0, cfg.push_speed)
        steer = jnp.clip(
            jnp.arctan2(cfg.lateral_gain * lateral, jnp.maximum(along, cfg.lookahead)),
            -jnp.deg2rad(cfg.max_heading_deg),
            jnp.deg2rad(cfg.max_heading_deg),
        )
        heading = ts.params[2] - steer * jnp.clip(
            along / cfg.steer_fade, 0.0, 1.0
        )  # straight at the goal
        e_yaw = K.wrap_angle(yaw - heading, jnp)
        v = v * jnp.clip(
            1.0 - jnp.abs(e_yaw) / jnp.deg2rad(cfg.turn_first_deg), 0.0, 1.0
        )  # turn first, then go
        omega = jnp.clip(-cfg.yaw_gain * e_yaw, -cfg.max_turn, cfg.max_turn)
        # pads can only push: every turn also drives the box forward, so turn less once at the goal
        omega = omega * jnp.clip((along - cfg.stop_short) / cfg.turn_fade, cfg.min_turn_scale, 1.0)
        direction = u
        side = jnp.array([1.0, -1.0])
        cur = self._contact_points(c[:2], yaw, pad_back)
        fwd = (
            v - omega * side * cfg.contact_dy
        )  # per pad: forward displacement of its contact point
        fwd = fwd + jnp.where(fwd > 1e-3, cfg.press, 0.0)  # press into the face only while pushing
        push_xy = cur + fwd[:, None] * direction[None]
        # drag: the pads also move sideways (goal frame) against the lateral error; while the box slides
        # forward, pad friction moves it sideways without turning it
        fmin = jnp.maximum(jnp.min(fwd) - cfg.press, 0.0)
        drag = jnp.clip(-cfg.drag_gain * lateral, -cfg.drag_ratio * fmin, cfg.drag_ratio * fmin)
        push_xy = push_xy + drag * wg[None]
        retreat = self._contact_points(c[:2], yaw, pad_back + cfg.retreat)
        # TCP xy = tip xy for a vertical gripper
        z_app = jnp.full((2, 1), cfg.approach_z)
        z_push = jnp.full((2, 1), cfg.push_z)
        tgt = jnp.select(
            [ph == APPROACH, ph == DESCEND, ph == PUSH],
            [
                jnp.concatenate([behind, z_app], -1),
                jnp.concatenate([behind, z_push], -1),
                jnp.concatenate([push_xy, z_push], -1),
            ],
            jnp.concatenate([retreat, z_push], -1),
        )
        speed = jnp.where(ph == PUSH, 2.0 * cfg.push_speed, cfg.max_dpos)
        eul = jnp.broadcast_to(jnp.asarray(C.HOME_EULER, jnp.float32), (2, 3))
        close = jnp.ones((2,), jnp.float32)
        grip = jnp.full((2,), C.GRIPPER_CLOSE_CMD_DEG, jnp.float32)
        return self.move_action(env_state, tgt, eul, grip, close, speed)

    def gaze_target(self, env_state, ts):
        """set: the middle of the box's near top edge (where the hands go); then its far edge (vs the goal line)."""
        c, yaw = self.box_pose(env_state)
        u, _ = self._frame(yaw)
        hx, _, hz = self.box_half
        top = c[2] + hz
        near = jnp.append(c[:2] - hx * u, top)
        far = jnp.append(c[:2] + hx * u, top)
        return jnp.where(ts.achieved[0], far, near)
