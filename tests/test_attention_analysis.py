"""Attention analysis: hand-checked aggregation and contrasts, and the CLI on a smoke checkpoint
(offline on a tiny written dataset, and closed loop for a few steps)."""

import json
import math
import os

import numpy as np
import pytest

from dail_jax import attention_analysis as aa
from dail_jax import train
from dail_jax.data import DatasetMeta, Episode, write_dataset

from _helpers import smoke

R5 = math.sqrt(5.0)


def _ep(left, right, labels):
  w = {"image": np.ones(len(left)), "gaze": np.arange(len(left), dtype=float),
       "left": np.asarray(left, float), "right": np.asarray(right, float)}
  return w, np.asarray(labels)


def test_identity_attention_gives_token_counts():
  # Identity heads: rollout is the identity, so each domain receives its number of tokens.
  attn = np.broadcast_to(np.eye(23), (5, 3, 23, 23))
  w = aa._domain_series(attn)
  for k, n in (("image", 1), ("gaze", 2), ("left", 10), ("right", 10)):
    np.testing.assert_allclose(w[k], np.full(5, n))


def test_aggregation_and_contrasts_by_hand():
  eps = [
      _ep([1, 2, 3, 4], [4, 3, 2, 1], [0, 0, 1, 1]),  # z(1,2,3,4) = (-3,-1,1,3)/sqrt(5)
      _ep([1, 2, 3, 4, 9], [4, 3, 2, 1, 9], [0, 0, 1, 1, -1]),  # trailing unlabelled step is cut
      _ep([2, 2, 2, 2], [1, 3, 1, 3], [0, 1, 0, 1]),  # left constant -> z = 0; right z = (-1,1,-1,1)
      _ep([5], [5], [0]),  # one labelled step: cannot be normalised, dropped
  ]
  col = aa.Collected("pick", "offline", ("apple", "orange"), [e[0] for e in eps], [e[1] for e in eps],
                     [f"x:{i}" for i in range(4)])
  res = aa.analyse(col, length=7)
  assert res["num_episodes"] == 4 and res["num_episodes_used"] == 3
  apple, orange = res["by_subtask"]["apple"], res["by_subtask"]["orange"]
  # apple steps: ep0/ep1 left (-3,-1)/R5, ep2 left (0, 0) -> mean -4/(3 R5) over 6 steps
  assert apple["left"]["steps"] == 6
  np.testing.assert_allclose(apple["left"]["mean"], -8 / R5 / 6)
  np.testing.assert_allclose(apple["right"]["mean"], (8 / R5 - 2) / 6)
  np.testing.assert_allclose(orange["left"]["mean"], 8 / R5 / 6)
  np.testing.assert_allclose(orange["right"]["mean"], (-8 / R5 + 2) / 6)
  c_apple, c_orange = res["contrasts"]
  assert c_apple["name"] == "apple: left - right" and c_apple["n"] == 3
  per_ep = np.array([-4 / R5, -4 / R5, 1.0])  # episode means of left - right during apple
  np.testing.assert_allclose(c_apple["mean"], per_ep.mean())
  h = 1.959963984540054 * per_ep.std(ddof=1) / math.sqrt(3)
  np.testing.assert_allclose(c_apple["ci95"], [per_ep.mean() - h, per_ep.mean() + h])
  np.testing.assert_allclose(c_orange["mean"], per_ep.mean())  # orange: right - left, symmetric here
  assert aa.verdict(c_apple) == "not reproduced"  # CI includes 0 and the mean is negative
  assert aa.verdict({"mean": 0.5, "ci95": [0.1, 0.9]}) == "reproduced"
  assert aa.verdict({"mean": 0.5, "ci95": [-0.1, 1.1]}) == "mixed"
  assert aa.verdict({"mean": -0.5, "ci95": [-0.9, -0.1]}) == "not reproduced"
  # time series: 7 points, ep0 and ep1 identical, ep2 left = 0 -> first point mean = -2 / R5
  assert len(res["time_series"]["left"]["mean"]) == 7
  np.testing.assert_allclose(res["time_series"]["left"]["mean"][0], (-3 / R5 * 2 + 0) / 3)


def test_box_push_contrast_same_domain_across_subtasks():
  eps = [_ep([0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 1]), _ep([0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 1])]
  eps[0][0]["image"] = np.array([1.0, 1.0, 2.0, 2.0])  # z = (-1, -1, 1, 1): push - set = 2
  eps[1][0]["image"] = np.array([1.0, 1.0, 1.0, 3.0])
  col = aa.Collected("box_push", "offline", ("set", "push"), [e[0] for e in eps], [e[1] for e in eps], ["a", "b"])
  (c,) = aa.analyse(col)["contrasts"]
  z1 = (np.array([1, 1, 1, 3.0]) - 1.5) / np.std([1, 1, 1, 3.0])
  np.testing.assert_allclose(c["mean"], (2.0 + z1[2:].mean() - z1[:2].mean()) / 2)


# -------------------------------------------------------------------------------- smoke CLI

@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
  wd = str(tmp_path_factory.mktemp("att") / "transformer")
  train.run(smoke(**{"train.max_steps": 2}), wd)
  return wd


def _dataset(path, n=4, T=5, size=64):
  rng = np.random.default_rng(0)
  meta = DatasetMeta(task="pick", subtask_names=("apple", "orange"), image_size=(size, size))
  eps = []
  for i in range(n):
    state = rng.normal(size=(T, 22)).astype(np.float32)
    state[:, 2:12][:, 9] = 40.0
    state[:, 12:22][:, 9] = 40.0
    eps.append(Episode(images=rng.integers(0, 255, (T, size, size, 3), dtype=np.uint8), state=state,
                       gaze=np.full((T, 2), 0.5), action=np.zeros((T, 14)),
                       gripper_close=np.zeros((T, 2), np.uint8),
                       subtask=np.array([0, 0, 1, 1, -1][:T], np.int8), success=np.ones(2, bool), seed=i,
                       initial_qpos=np.zeros(1), initial_qvel=np.zeros(1)))
  return write_dataset(path, meta, eps)


def _check_out(out, mode, n):
  assert sorted(os.listdir(out)) == ["attention.json", "attention_by_subtask.png", "attention_time_series.png"]
  res = json.load(open(os.path.join(out, "attention.json")))
  assert res["mode"] == mode and res["num_episodes"] == n and res["subtask_names"] == ["apple", "orange"]
  assert [c["name"] for c in res["contrasts"]] == ["apple: left - right", "orange: right - left"]
  for f in ("attention_by_subtask.png", "attention_time_series.png"):
    assert open(os.path.join(out, f), "rb").read(8) == b"\x89PNG\r\n\x1a\n"
  return res


def test_cli_offline_on_validation_episodes(ckpt, tmp_path, capsys):
  path = _dataset(str(tmp_path / "d.h5"), n=10)
  out = str(tmp_path / "off")
  assert aa.main(["--checkpoint", ckpt, "--task", "pick", "--offline", "--dataset", path,
                  "--num-episodes", "5", "--no-progress", "--out", out]) == 0
  res = _check_out(out, "offline", 1)  # 10 episodes, val_fraction 0.1 -> one validation episode
  assert res["num_episodes_used"] == 1 and res["by_subtask"]["apple"]["left"]["steps"] == 2
  assert "pick (offline)" in capsys.readouterr().out
  # bad input: one line, exit 2, nothing written
  bad = str(tmp_path / "bad")
  assert aa.main(["--checkpoint", ckpt, "--task", "pick", "--offline", "--out", bad]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "synthetic data" in err[0] and not os.path.exists(bad)


def test_cli_closed_loop_few_steps(ckpt, tmp_path):
  out = str(tmp_path / "cl")
  assert aa.main(["--checkpoint", ckpt, "--task", "pick", "--initial-positions", "random", "--seed", "3",
                  "--num-episodes", "2", "--steps", "3", "--no-progress", "--out", out]) == 0
  res = _check_out(out, "closed_loop", 2)
  # a 2-step smoke model picks nothing in 3 steps: every step is labelled 'apple' (the first subtask)
  assert res["num_episodes_used"] == 2 and res["by_subtask"]["apple"]["left"]["steps"] == 6
  assert res["by_subtask"]["orange"]["left"]["steps"] == 0
  assert res["sources"][0].startswith("random:")
