"""Attention analysis: hand-checked aggregation and contrasts, and the CLI on a smoke checkpoint
(offline on a tiny written dataset, and closed loop for a few steps)."""

import json
import math
import os

import numpy as np
import pytest

from dail_jax.analysis import collect as aa
from dail_jax.training import loop as train
from dail_jax.evaluation import inputs
from dail_jax.data import DatasetMeta, Episode, write_dataset

from _helpers import smoke

R5 = math.sqrt(5.0)


def _ep(left, right, labels):
    w = {
        "image": np.ones(len(left)),
        "gaze": np.arange(len(left), dtype=float),
        "left": np.asarray(left, float),
        "right": np.asarray(right, float),
    }
    return w, np.asarray(labels)


def test_identity_attention_gives_token_counts():
    # Identity heads: rollout is the identity, so each domain receives its number of tokens.
    attn = np.broadcast_to(np.eye(23), (5, 3, 23, 23))
    w = aa._domain_series(attn)
    for k, n in (("image", 1), ("gaze", 2), ("left", 10), ("right", 10)):
        np.testing.assert_allclose(w[k], np.full(5, n))


def test_aggregation_and_one_pick_contrast_by_hand():
    eps = [
        _ep([1, 2, 3, 4], [4, 3, 2, 1], [0, 0, 1, 1]),  # z(1,2,3,4) = (-3,-1,1,3)/sqrt(5)
        _ep([1, 2, 3, 4, 9], [4, 3, 2, 1, 9], [0, 0, 1, 1, -1]),  # trailing unlabelled step is cut
        _ep(
            [2, 2, 2, 2], [1, 3, 1, 3], [0, 1, 0, 1]
        ),  # left constant -> z = 0; right z = (-1,1,-1,1)
        _ep([5], [5], [0]),  # one labelled step: cannot be normalised, dropped
    ]
    col = aa.Collected(
        "pick",
        "offline",
        ("apple", "orange"),
        [e[0] for e in eps],
        [e[1] for e in eps],
        [f"x:{i}" for i in range(4)],
    )
    res = aa.analyse(col, length=7)
    assert res["num_episodes"] == 4 and res["num_episodes_used"] == 3
    apple, orange = res["by_subtask"]["apple"], res["by_subtask"]["orange"]
    # apple steps: ep0/ep1 left (-3,-1)/R5, ep2 left (0, 0) -> mean -4/(3 R5) over 6 steps
    assert apple["left"]["steps"] == 6
    np.testing.assert_allclose(apple["left"]["mean"], -8 / R5 / 6)
    np.testing.assert_allclose(apple["right"]["mean"], (8 / R5 - 2) / 6)
    np.testing.assert_allclose(orange["left"]["mean"], 8 / R5 / 6)
    np.testing.assert_allclose(orange["right"]["mean"], (-8 / R5 + 2) / 6)
    (c,) = res["contrasts"]  # ONE Pick contrast; apple and orange are its parts
    assert c["name"] == "working arm - idle arm" and c["n"] == 3
    assert [p["name"] for p in c["parts"]] == ["apple: left - right", "orange: right - left"]
    per_ep = np.array([-4 / R5, -4 / R5, 1.0])  # episode means of the working minus the idle arm
    np.testing.assert_allclose(c["mean"], per_ep.mean())
    h = 1.959963984540054 * per_ep.std(ddof=1) / math.sqrt(3)
    np.testing.assert_allclose(c["ci95"], [per_ep.mean() - h, per_ep.mean() + h])
    np.testing.assert_allclose([p["mean"] for p in c["parts"]], per_ep.mean())
    assert "random_init" not in c["null"]  # no null model was collected
    assert not c["beats_null"] and c["null_ci95_hi"] is None
    assert aa.verdict(c) == "not reproduced"  # the mean is negative
    # time series: 7 points, ep0 and ep1 identical, ep2 left = 0 -> first point mean = -2 / R5
    assert len(res["time_series"]["left"]["mean"]) == 7
    np.testing.assert_allclose(res["time_series"]["left"]["mean"][0], (-3 / R5 * 2 + 0) / 3)


def test_the_two_pick_statements_are_one_statistic():
    """After z-normalisation, orange's right - left is apple's left - right times n_apple / n_orange
    in every episode (the reason they are counted once)."""
    rng = np.random.default_rng(0)
    for n_apple, n_orange in ((3, 9), (20, 7)):
        lab = np.r_[np.zeros(n_apple, int), np.ones(n_orange, int)]
        w = {d: rng.normal(size=lab.size) for d in aa.DOMAINS}
        col = aa.Collected("pick", "offline", ("apple", "orange"), [w], [lab], ["x"])
        apple, orange = aa.analyse(col)["contrasts"][0]["parts"]
        np.testing.assert_allclose(orange["mean"], apple["mean"] * n_apple / n_orange)


def _verdict_case(trained, null, labels):
    col = aa.Collected(
        "pick", "offline", ("apple", "orange"), trained, labels, ["x"] * len(labels), null, 1
    )
    return aa.analyse(col)["contrasts"][0]


def test_nulls_decide_the_verdict():
    rng = np.random.default_rng(1)
    labels, step, drift, flat = [], [], [], []
    for _ in range(24):
        T = int(rng.integers(30, 60))
        b = int(rng.integers(T // 3, 2 * T // 3))
        lab = np.r_[np.zeros(b, int), np.ones(T - b, int)]
        noise = lambda: 0.3 * rng.normal(size=T)
        on = (lab == 0).astype(float)
        # attention that switches arms exactly at the subtask boundary
        step.append(
            {"image": noise(), "gaze": noise(), "left": on + noise(), "right": 1 - on + noise()}
        )
        # attention that drifts from left to right over the episode, blind to the boundary
        ramp = np.linspace(1, 0, T)
        drift.append(
            {"image": noise(), "gaze": noise(), "left": ramp + noise(), "right": 1 - ramp + noise()}
        )
        flat.append({d: noise() for d in aa.DOMAINS})
        labels.append(lab)
    good = _verdict_case(step, flat, labels)
    assert good["null"]["random_init"]["n"] == good["n"] == 24
    assert good["beats_null"] and aa.verdict(good) == "reproduced"
    # a "trained" model no better than the random-initialised one does not pass, though its CI is above 0
    same = _verdict_case(step, step, labels)
    assert same["ci95"][0] > 0 and not same["beats_null"] and aa.verdict(same) == "not reproduced"
    # drift: the working-arm contrast is positive and above the random model's, but (the mean of the
    # two parts of a linear ramp does not depend on where the boundary is) not above shuffled boundaries
    d = _verdict_case(drift, flat, labels)
    assert d["ci95"][0] > 0 and d["null"]["random_init"]["ci95"][1] < d["ci95"][0]
    assert d["ci95"][0] <= d["null"]["shuffled_boundaries"]["ci95"][1]
    assert not d["beats_null"] and aa.verdict(d) != "reproduced"
    # the step model's boundaries matter: shuffled, its contrast falls well below the real one
    assert good["null"]["shuffled_boundaries"]["ci95"][1] < good["ci95"][0]


def test_shuffle_boundaries_keeps_runs_and_order():
    rng = np.random.default_rng(0)
    lab = np.r_[np.zeros(5, int), np.ones(7, int), np.full(3, 2)]
    seen = set()
    for _ in range(50):
        sh = aa.shuffle_boundaries(lab, rng)
        assert (
            sh.size == lab.size
            and list(dict.fromkeys(sh)) == [0, 1, 2]
            and np.all(np.diff(sh) >= 0)
        )
        seen.add(tuple(sh))
    assert len(seen) > 10  # the boundaries move


def test_box_push_set_and_push_parts():
    eps = [
        _ep([0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 1]),
        _ep([0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 1]),
    ]
    eps[0][0]["image"] = np.array([1.0, 1.0, 2.0, 2.0])  # z = (-1, -1, 1, 1): both parts 1
    eps[1][0]["image"] = np.array([1.0, 1.0, 1.0, 3.0])
    col = aa.Collected(
        "box_push", "offline", ("set", "push"), [e[0] for e in eps], [e[1] for e in eps], ["a", "b"]
    )
    (c,) = aa.analyse(col)["contrasts"]
    assert [p["name"] for p in c["parts"]] == ["set: arms - image", "push: image - arms"]
    z1 = (np.array([1, 1, 1, 3.0]) - 1.5) / np.std([1, 1, 1, 3.0])
    set_part = np.array([1.0, -z1[:2].mean()])  # arms (z = 0) - image while setting
    push_part = np.array([1.0, z1[2:].mean()])  # image - arms while pushing
    np.testing.assert_allclose([p["mean"] for p in c["parts"]], [set_part.mean(), push_part.mean()])
    np.testing.assert_allclose(c["mean"], ((set_part + push_part) / 2).mean())


# -------------------------------------------------------------------------------- smoke CLI


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    wd = str(tmp_path_factory.mktemp("att") / "transformer")
    train.run(smoke(**{"train.max_steps": 2}), wd)
    return wd


def _dataset(path, n=4, T=5, size=64, one_arm_moves=False):
    """Random episodes labelled apple for the first T // 2 steps (the last step unlabelled when T is
    odd); ``one_arm_moves``: only the left arm's state changes during the apple, only the right's
    during the orange (inputs that a random network's attention can follow)."""
    rng = np.random.default_rng(0)
    meta = DatasetMeta(task="pick", subtask_names=("apple", "orange"), image_size=(size, size))
    eps = []
    half = T // 2
    subtask = np.r_[np.zeros(half), np.ones(half), -np.ones(T - 2 * half)].astype(np.int8)
    for i in range(n):
        state = rng.normal(size=(T, 22)).astype(np.float32)
        if one_arm_moves:
            state[half:, 2:12] = state[half - 1, 2:12]
            state[:half, 12:22] = state[half, 12:22]
        state[:, 2:12][:, 9] = 40.0
        state[:, 12:22][:, 9] = 40.0
        eps.append(
            Episode(
                images=rng.integers(0, 255, (T, size, size, 3), dtype=np.uint8),
                state=state,
                gaze=np.full((T, 2), 0.5),
                action=np.zeros((T, 14)),
                gripper_close=np.zeros((T, 2), np.uint8),
                subtask=subtask,
                success=np.ones(2, bool),
                seed=i,
                initial_qpos=np.zeros(1),
                initial_qvel=np.zeros(1),
            )
        )
    return write_dataset(path, meta, eps)


def _check_out(out, mode, n, null_seed=aa.NULL_SEED):
    assert sorted(os.listdir(out)) == [
        "attention.json",
        "attention_by_subtask.png",
        "attention_time_series.png",
    ]
    res = json.load(open(os.path.join(out, "attention.json")))
    assert (
        res["mode"] == mode
        and res["num_episodes"] == n
        and res["subtask_names"] == ["apple", "orange"]
    )
    (c,) = res["contrasts"]
    assert c["name"] == "working arm - idle arm"
    assert (
        c["null"]["random_init"]["init_seed"] == null_seed
        and c["null"]["random_init"]["n"] == c["n"]
    )
    assert c["null"]["shuffled_boundaries"]["n"] == c["n"]
    for f in ("attention_by_subtask.png", "attention_time_series.png"):
        assert open(os.path.join(out, f), "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    return res


@pytest.mark.slow
def test_cli_offline_on_validation_episodes(ckpt, tmp_path, capsys):
    path = _dataset(str(tmp_path / "d.h5"), n=10)
    out = str(tmp_path / "off")
    assert (
        aa.main(
            [
                "--checkpoint",
                ckpt,
                "--task",
                "pick",
                "--offline",
                "--dataset",
                path,
                "--num-episodes",
                "5",
                "--no-progress",
                "--null-seed",
                "5",
                "--out",
                out,
            ]
        )
        == 0
    )
    res = _check_out(
        out, "offline", 1, null_seed=5
    )  # 10 episodes, val_fraction 0.1 -> one validation episode
    assert res["num_episodes_used"] == 1 and res["by_subtask"]["apple"]["left"]["steps"] == 2
    assert "pick (offline)" in capsys.readouterr().out
    # bad input: one line, exit 2, nothing written
    bad = str(tmp_path / "bad")
    assert aa.main(["--checkpoint", ckpt, "--task", "pick", "--offline", "--out", bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "synthetic data" in err[0] and not os.path.exists(bad)


@pytest.mark.slow
def test_cli_closed_loop_few_steps(ckpt, tmp_path):
    out = str(tmp_path / "cl")
    assert (
        aa.main(
            [
                "--checkpoint",
                ckpt,
                "--task",
                "pick",
                "--initial-positions",
                "random",
                "--seed",
                "3",
                "--num-episodes",
                "2",
                "--steps",
                "3",
                "--no-progress",
                "--out",
                out,
            ]
        )
        == 0
    )
    res = _check_out(out, "closed_loop", 2)
    # a 2-step smoke model picks nothing in 3 steps: every step is labelled 'apple' (the first subtask)
    assert res["num_episodes_used"] == 2 and res["by_subtask"]["apple"]["left"]["steps"] == 6
    assert res["by_subtask"]["orange"]["left"]["steps"] == 0
    (c,) = res["contrasts"]  # no episode reached the orange: the contrast is undefined, not a pass
    assert c["n"] == 0 and c["null"]["random_init"]["n"] == 0 and aa.verdict(c) != "reproduced"
    assert res["sources"][0].startswith("random:")


@pytest.mark.slow
def test_a_random_model_does_not_pass(ckpt, tmp_path):
    """A random-initialised tiny Transformer analysed as if it were trained, on episodes in which
    one arm moves at a time: its working-arm contrast does not beat the nulls."""
    ck = inputs.load_checkpoint(ckpt, "pick", "transformer")
    ck = {**ck, "params": aa.null_params(ck, seed=1)}  # another fresh init than the null's
    path = _dataset(str(tmp_path / "moving.h5"), n=60, T=12, one_arm_moves=True)
    col = aa.collect_offline("pick", ck, path, 64, progress=False)
    (c,) = aa.analyse(col)["contrasts"]
    assert c["n"] == len(col.weights) == 6  # the validation tenth of 60 episodes
    ri = c["null"]["random_init"]
    assert ri["n"] == c["n"] and np.all(np.isfinite(ri["ci95"])) and ri["mean"] != c["mean"]
    assert not c["beats_null"] and aa.verdict(c) != "reproduced"
