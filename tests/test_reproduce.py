"""experiments.reproduce at smoke scale: every artifact, resumability, and verdicts that follow
from the numbers written beside them."""

import json
import os
import re

import pytest

from dail_jax import reproduce as rp


def test_claim_verdict_rule():
  c = lambda lo, hi: {"ci95": [lo, hi], "diff": (lo + hi) / 2}
  assert rp.claim_verdict([c(0.1, 0.3), c(0.01, 0.2)]) == "reproduced"
  assert rp.claim_verdict([c(0.1, 0.3), c(-0.1, 0.2)]) == "mixed"
  assert rp.claim_verdict([c(-0.1, 0.3), c(-0.3, -0.1)]) == "not reproduced"
  assert rp.claim_verdict([{"ci95": [None, None], "diff": None}]) == "not reproduced"  # undefined CI is a tie
  assert rp.claim_verdict([]) == "not run"


def _independent_verdict(comps):
  """The documented rule, re-implemented from the JSON numbers only."""
  if not comps:
    return "not run"
  wins = sum(1 for c in comps if c["ci95"][0] is not None and c["ci95"][0] > 0)
  return "reproduced" if wins == len(comps) else ("not reproduced" if wins == 0 else "mixed")


def _mtimes(root):
  return {os.path.join(r, f): os.stat(os.path.join(r, f)).st_mtime_ns
          for r, _, fs in os.walk(root) for f in fs}


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
  out = str(tmp_path_factory.mktemp("repro") / "smoke")
  logs = []
  r = rp.run("smoke", out, ["pick"], progress=False, log=logs.append)
  return out, r, logs


def test_smoke_pipeline_artifacts_and_verdicts(smoke):
  out, r, _ = smoke
  assert all(s["status"] == "ran" for s in r["stages"])
  names = [s["stage"] for s in r["stages"]]
  assert names[0] == "pick/demos" and names[-1] == "report"
  assert len([n for n in names if "/train/" in n]) == 6  # 3 models x seeds 0, 1
  assert os.path.isfile(os.path.join(out, "data", "pick.h5"))
  for m in ("transformer", "baseline", "baseline_gap"):
    for s in (0, 1):
      info = json.load(open(os.path.join(out, "runs", "pick", f"{m}_s{s}", "train_done.json")))
      assert info["step"] == 4 and info["model"] == m and info["seed"] == s
  ev = os.path.join(out, "eval", "pick")
  assert {"results.json", "episodes.jsonl", "summary.md", "success.png"} <= set(os.listdir(ev))
  res = json.load(open(os.path.join(ev, "results.json")))
  assert [m["label"] for m in res["models"]] == [f"{m}_s{s}" for m in ("transformer", "baseline", "baseline_gap")
                                                  for s in (0, 1)]
  assert res["num_episodes"] == 4
  for s in (0, 1):
    a = os.path.join(out, "attention", f"pick_s{s}")
    assert sorted(os.listdir(a)) == ["attention.json", "attention_by_subtask.png", "attention_time_series.png"]
  md = open(r["results"]).read()
  data = json.load(open(r["json"]))
  assert r["results"] == os.path.join(out, "RESULTS.md")
  # every claim's verdict follows from its comparisons (recomputed here from the JSON numbers)
  for key, claim in data["claims"].items():
    v = _independent_verdict(claim["comparisons"])
    assert claim["verdict"] == v
    assert f"**Claim ({key}) {v}**" in md
  a = data["claims"]["a"]["comparisons"]
  assert len(a) == 2 * 2 * 2  # apple/orange x baseline/baseline_gap x seeds
  wins = sum(1 for c in a if c["ci95"][0] > 0)
  assert f"{wins} of 8 paired comparisons" in md
  # ours beside the paper's: the Pick rates in the table are the ones in results.json
  t0 = res["models"][0]["subtasks"]["apple"]
  assert f"| transformer_s0 | {100 * t0['success_rate']:.1f}% [" in md
  assert "no numbers in the tex" in md and "Smoke scale" in md
  assert data["claims"]["b"]["verdict"] == "not run"  # BoxPush is not in the smoke run
  assert len(data["claims"]["d"]["comparisons"]) == 4  # 2 Pick contrasts x 2 seeds


def test_rerun_skips_completed_stages(smoke):
  out, _, _ = smoke
  before = _mtimes(out)
  logs = []
  r = rp.run("smoke", out, ["pick"], progress=False, log=logs.append)
  assert all(s["status"].startswith("skipped") for s in r["stages"]), r["stages"]
  assert _mtimes(out) == before  # nothing rewritten
  # remove one stage's outputs: only that stage and the report run again
  import shutil
  shutil.rmtree(os.path.join(out, "attention", "pick_s1"))
  r = rp.run("smoke", out, ["pick"], progress=False, log=logs.append)
  ran = [s["stage"] for s in r["stages"] if s["status"] == "ran"]
  assert ran == ["pick/attention/transformer_s1", "report"]
  assert re.search(r"\| pick/attention/transformer_s1 \| ran \|", open(r["results"]).read())


def test_bad_arguments_one_line(tmp_path, capsys):
  assert rp.main(["--scale", "smoke", "--tasks", "pik", "--out", str(tmp_path / "o")]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "task 'pik' is not available" in err[0]
  assert not os.path.exists(tmp_path / "o")
