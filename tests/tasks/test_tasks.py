"""Tasks: experts succeed (with injected noise), gaze projection = renderer, the generator CLI refuses bad arguments."""

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dail_jax import tasks
from dail_jax.sim import render
from dail_jax.tasks import gaze, rollout

B = 4


@pytest.fixture(scope="module")
def pick():
    return tasks.get_task("pick")


@pytest.fixture(scope="module")
def pick_noisy_rollout(pick):
    noise = rollout.default_noise_config()
    noise.prob = 0.08
    r = rollout.Rollout(pick, image_size=None, noise=noise)
    return r.run(rollout.episode_seeds(123, 0, B))


@pytest.mark.slow
def test_pick_expert_succeeds_under_noise(pick_noisy_rollout):
    out = pick_noisy_rollout
    assert not out["failed"].any()
    np.testing.assert_array_equal(out["success"], True)
    # both objects still held and lifted at the end (no creep-out after the subtask latched)
    np.testing.assert_array_equal(out["metrics"]["apple_held_at_end"], True)
    np.testing.assert_array_equal(out["metrics"]["orange_held_at_end"], True)
    assert (out["metrics"]["apple_height_m"] > 0.05).all() and (
        out["metrics"]["orange_height_m"] > 0.05
    ).all()
    # apple first, then orange; labels follow the operator's phase
    assert (out["first_step"][:, 0] < out["first_step"][:, 1]).all()
    for i in range(B):
        sub = out["subtask"][i]
        t_apple, t_orange = out["first_step"][i]
        assert (
            (sub[:t_apple] == 0).all()
            and (sub[t_apple:t_orange] == 1).all()
            and (sub[t_orange:] == -1).all()
        )


@pytest.mark.slow
def test_box_push_expert_succeeds():
    task = tasks.get_task("box_push")
    out = rollout.Rollout(task, image_size=None).run(rollout.episode_seeds(0, 0, B))
    assert not out["failed"].any()
    # The set always succeeds; the push is chaotic in float32 rounding (989/1000 measured,
    # docs/TASKS.md): which world misses changes with the batch size and with MJX's kinematics vs
    # sim.fast_kinematics, so of B=4 worlds one may miss.
    success = np.asarray(out["success"])
    assert success[:, 0].all() and success[:, 1].sum() >= B - 1, success
    pushed = success[:, 1]
    assert (out["first_step"][pushed, 0] < out["first_step"][pushed, 1]).all()  # set, then push
    m = out["metrics"]
    cfg = task.config
    assert (m["orientation_error_deg"][pushed] <= cfg.success_deg).all()
    assert (m["top_left_error_mm"][pushed] <= cfg.success_mm).all()
    assert (m["top_right_error_mm"][pushed] <= cfg.success_mm).all()
    # the box really moved from its sampled start to the goal
    start_x = out["object_pos"][:, 0, 0, 0]
    assert (out["object_pos"][:, -1, 0, 0] - start_x > 0.1).all()


def test_box_push_metrics_are_corner_errors():
    """Metrics from a hand-placed box: 90 deg off and shifted -> known errors."""
    task = tasks.get_task("box_push")
    init = jax.jit(task.sample_init)(jax.random.PRNGKey(0))
    gx, gy, _ = task.config.goal
    dx = 0.02
    obj = init.object_qpos.at[task.box_obj, :3].set(jnp.array([gx + dx, gy, task.box_half[2]]))
    obj = obj.at[task.box_obj, 3:].set(jnp.array([1.0, 0, 0, 0]))
    s, ts = task.reset_from_init(init.replace(object_qpos=obj), jax.random.PRNGKey(1))
    ori, e_l, e_r = (float(x) for x in task.errors(s, ts))
    assert ori < 1e-3 and abs(e_l - 1000 * dx) < 0.5 and abs(e_r - 1000 * dx) < 0.5
    yaw = np.deg2rad(10.0)
    obj = (
        obj.at[task.box_obj, :3]
        .set(jnp.array([gx, gy, task.box_half[2]]))
        .at[task.box_obj, 3:]
        .set(jnp.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]))
    )
    s, ts = task.reset_from_init(init.replace(object_qpos=obj), jax.random.PRNGKey(1))
    ori, e_l, e_r = (float(x) for x in task.errors(s, ts))
    hx, hy, _ = task.box_half
    corner = np.hypot(
        hx, hy
    )  # a rotation by yaw about the centre moves a corner by 2 r sin(yaw / 2)
    moved = 2000 * corner * np.sin(yaw / 2)
    np.testing.assert_allclose([ori, e_l, e_r], [10.0, moved, moved], rtol=1e-3)
    det = np.asarray(task.detect(s, ts))
    assert not det[1]  # 10 deg > success_deg


@pytest.mark.slow
def test_noise_changes_executed_not_labels(pick, pick_noisy_rollout):
    out = pick_noisy_rollout
    diff = np.abs(out["executed"] - out["action"]).max(-1)  # (B, T)
    assert (diff > 1e-4).mean() > 0.08  # perturbation segments happened
    assert (diff == 0).mean() > 0.3  # and between them the expert's action was executed as labelled
    # labels obey the expert's speed limits even where the executed action did not
    cfg = pick.config
    dpos = np.linalg.norm(out["action"].reshape(B, -1, 2, 7)[..., :3], axis=-1)
    assert dpos.max() <= cfg.max_dpos + 1e-5
    assert (
        np.linalg.norm(out["executed"].reshape(B, -1, 2, 7)[..., :3], axis=-1).max() > cfg.max_dpos
    )


def test_expert_label_corrects_a_perturbation(pick):
    """Push the left arm off course for one step; the next label points back (closed-loop expert)."""
    env = pick.env
    s, ts = jax.jit(pick.reset)(jax.random.PRNGKey(5))
    expert = jax.jit(pick.expert)
    a0, c0 = expert(s, ts, jax.random.PRNGKey(0))
    off = jnp.zeros(14).at[1].set(0.03)  # 3 cm sideways (+y) on the left arm
    s1 = jax.jit(env.step)(s, a0 + off, c0)
    ts1 = jax.jit(pick.update)(s1, ts)
    a1, _ = expert(s1, ts1, jax.random.PRNGKey(1))
    pos0, pos1 = env.tcp_poses(s.data)[0], env.tcp_poses(s1.data)[0]
    assert float(a0[1]) < 0.0  # the expert wanted to go -y (toward the apple) ...
    assert float(pos1[0, 1] - pos0[0, 1]) > 0.01  # ... the perturbation moved the arm +y instead
    assert float(a1[1]) < -0.01  # and the next label steers back


def test_gaze_projection_matches_renderer(pick):
    """The projected apple/orange centres land on pixels whose segmentation is that object's geom."""
    s, ts = jax.jit(pick.reset)(jax.random.PRNGKey(3))
    H = W = 96
    cam = render.Camera.create(pick.mj_model, "head_left", H, W)
    scene = render.Scene.create(pick.mj_model)
    seg, _ = jax.jit(lambda d: render.render_seg(cam, scene, d))(s.data)
    seg = np.asarray(seg)
    m = pick.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.data.qpos)
    mujoco.mj_forward(m, d)
    cid = gaze.camera_id(pick.env, "head_left")
    for name in ("apple", "orange"):
        gid = pick.geom_id(name)
        p = np.asarray(s.data.geom_xpos[gid])
        xy, depth = gaze.project(pick.env, s.data, p)
        col, row = int(float(xy[0]) * W), int(float(xy[1]) * H)
        assert 0 <= col < W and 0 <= row < H and float(depth) > 0
        assert seg[row, col] == gid, (name, seg[row - 1 : row + 2, col - 1 : col + 2])
        # and MuJoCo's own ray through that pixel centre hits the same geom
        fovy = np.deg2rad(m.cam_fovy[cid])
        th = np.tan(fovy / 2)
        v = np.array([(2 * (col + 0.5) / W - 1) * th, (1 - 2 * (row + 0.5) / H) * th, -1.0])
        dirw = d.cam_xmat[cid].reshape(3, 3) @ (v / np.linalg.norm(v))
        geomid = np.zeros(1, np.int32)
        mujoco.mj_ray(m, d, d.cam_xpos[cid], dirw, None, 1, -1, geomid)
        assert geomid[0] == gid
        # exact inverse: the camera ray through the continuous projection passes through the centre
        x = (2 * float(xy[0]) - 1) * th
        y = (1 - 2 * float(xy[1])) * th
        ray = d.cam_xmat[cid].reshape(3, 3) @ np.array([x, y, -1.0])
        rel = p - d.cam_xpos[cid]
        cross = np.linalg.norm(np.cross(ray / np.linalg.norm(ray), rel))
        assert cross < 1e-4


def test_gaze_jitter_and_switch_lag(pick):
    """Fixation jitter has the configured spread; after a target switch the gaze lags 2-4 steps."""
    cfg = pick.config.gaze
    s, ts = jax.jit(pick.reset)(jax.random.PRNGKey(4))
    a = s.data.geom_xpos[pick.geom_id("apple")]
    o = s.data.geom_xpos[pick.geom_id("orange")]
    pa, _ = gaze.project(pick.env, s.data, a)
    po, _ = gaze.project(pick.env, s.data, o)

    @jax.jit
    def run(key):
        g0 = gaze.init(cfg, pick.env, s.data, a, key)
        targets = jnp.concatenate([jnp.broadcast_to(a, (40, 3)), jnp.broadcast_to(o, (12, 3))])

        def body(gs, tgt):
            g, gs = gaze.step(cfg, pick.env, s.data, gs, tgt)
            return gs, g

        return jax.lax.scan(body, g0, targets)[1]

    gs = np.asarray(jax.vmap(run)(jax.random.split(jax.random.PRNGKey(0), 64)))  # (64, 52, 2)
    sd = gaze.deg_to_norm(pick.env, cfg.jitter_deg)
    err = gs[:, 5:40] - np.asarray(pa)
    np.testing.assert_allclose(err.std(axis=(0, 1)), sd, rtol=0.35)
    assert np.abs(err.mean(axis=(0, 1))).max() < 0.5 * sd.max()
    d_a = np.linalg.norm(gs[:, 40:] - np.asarray(pa), axis=-1)
    d_o = np.linalg.norm(gs[:, 40:] - np.asarray(po), axis=-1)
    near_a = d_a < d_o
    # first switch step: still on the old target in every world (lag >= 2); by lag_max + 1 on the new one.
    assert near_a[:, : cfg.lag_min].all()
    assert (~near_a[:, cfg.lag_max + 1 :]).all()
    lags = near_a.sum(1)
    assert (
        lags.min() >= cfg.lag_min and lags.max() <= cfg.lag_max + 1 and len(set(lags.tolist())) > 1
    )


def test_generate_demos_bad_args_one_line(tmp_path, capsys):
    from experiments import generate_demos

    assert generate_demos.main(["--task", "nope", "--out", str(tmp_path / "x.h5")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: unknown task 'nope'") and "\n" not in err
    assert (
        generate_demos.main(["--task", "pick", "--num", "0", "--out", str(tmp_path / "x.h5")]) == 2
    )
    assert "--num must be >= 1" in capsys.readouterr().err
    out = ["--out", str(tmp_path / "x.h5")]
    assert generate_demos.main(["--task", "pick", "--config.task.no_such_key=1"] + out) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown config key 'task.no_such_key'; valid keys in task:" in err[0]
    assert generate_demos.main(["--task", "pick", "--set", "no_such_key=1"] + out) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "warning: --set is deprecated; use --config.task.KEY=VALUE",
        err[0],
    ]
    assert generate_demos.main(["--task", "pick", "--config.task.episode_steps=many"] + out) == 2
    assert "bad value 'many' for task.episode_steps" in capsys.readouterr().err
    assert tasks.paper_demo_count("pick") == 1030
    assert (
        tasks.paper_demo_count(
            "knot_tying", {"init_subtask": "pull_out", "last_subtask": "pull_out"}
        )
        == 607
    )
    assert (
        tasks.paper_demo_count("knot_tying") == 2251
    )  # full episodes: each subtask at least the paper's count
    assert not os.path.exists(tmp_path / "x.h5")


def test_generate_demos_task_overrides_reach_the_generator(tmp_path, monkeypatch, capsys):
    """--config.task.KEY=VALUE (and the deprecated --set KEY=VALUE, the same thing) edit the task
    config the demonstrations are generated with, nested fields too; the default count follows."""
    from dail_jax.data import generate as demos
    from experiments import generate_demos

    seen = []

    def fake_generate(task, num, out, **kw):
        seen.append((task, num, kw["task_config"]))
        raise demos.GenerateError("stop here")

    monkeypatch.setattr(demos, "generate", fake_generate)
    out = ["--out", str(tmp_path / "x.h5")]
    assert (
        generate_demos.main(
            ["--task", "pick", "--config.task.episode_steps=100", "--config.task.idle.scale", "0"]
            + out
        )
        == 2
    )
    task, num, cfg = seen[-1]
    assert (task, num, cfg.episode_steps, cfg.idle.scale) == ("pick", 1030, 100, 0.0)
    assert "name" not in cfg and cfg.x_range == tasks.default_config("pick").x_range
    assert "warning" not in capsys.readouterr().err
    knot = ["--task", "knot_tying"]
    sub = ["--config.task.init_subtask=pull_out", "--config.task.last_subtask=pull_out"]
    assert generate_demos.main(knot + sub + out) == 2
    assert (
        generate_demos.main(
            knot + ["--set", "init_subtask=pull_out", "--set"] + ["last_subtask=pull_out"] + out
        )
        == 2
    )
    assert capsys.readouterr().err.count("warning: --set is deprecated") == 1
    (_, n1, c1), (_, n2, c2) = seen[-2:]
    assert n1 == n2 == 607 and c1 == c2 and (c1.init_subtask, c1.last_subtask) == ("pull_out",) * 2


def test_base_helpers_shared_by_the_tasks(pick):
    """The task boilerplate in tasks/base.py: config lookup per task module, grasp fields, Init, yaw quaternion."""
    from dail_jax.tasks import base, box_push, knot_tying

    assert tasks.default_config("box_push") == box_push.default_config()
    assert (
        type(pick).default_config() == tasks.default_config("pick")
        and pick.config.lift_timeout == 25
    )
    kc = knot_tying.default_config()
    assert (kc.close_steps, kc.lift_timeout, kc.descend_timeout, kc.descend_speed) == (
        4,
        15,
        15,
        0.015,
    )
    with pytest.raises(KeyError, match="unknown field 'close_step'"):
        base.add_grasp_config(base.default_base_config(), close_step=3)
    init = pick.make_init(jax.random.PRNGKey(0), pick.default_object_qpos())
    assert np.abs(np.asarray(init.arm_q) - pick.home_q).max() <= pick.config.home_q_noise + 1e-6
    assert np.asarray(init.arm_q).std() > 0 and init.params.shape == (0,)
    np.testing.assert_array_equal(init.grip_deg, pick.config.open_deg)
    yaw = np.array([0.3, -1.2])
    q = np.asarray(base.yaw_quat(yaw))
    np.testing.assert_allclose(2 * np.arctan2(q[:, 3], q[:, 0]), yaw, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(pick.geom_ids(["apple", "orange"]), pick.obj_geoms)
    with pytest.raises(KeyError, match="no_such_geom"):
        pick.geom_ids(["apple", "no_such_geom"])
