"""experiments.reproduce at smoke scale: every artifact, resumability, and a report whose tables
and verdicts follow from the numbers written beside them (perturbing the numbers changes them)."""

import dataclasses
import json
import os
import re
import shutil

import jax
import numpy as np
import pytest

from dail_jax.reproduce import pipeline as rp
from dail_jax.training import loop as train
from dail_jax.evaluation import stats
from dail_jax.training.config import run_task

pytestmark = pytest.mark.slow  # every test here runs the pipeline (pyproject.toml's slow marker)

# The smoke scale (make run's) with 30-step evaluation episodes instead of Pick's 110: these tests
# are about the stages, their artifacts and the report, which do not depend on the episode length
# (the evaluator's own tests run whole episodes); the evaluation of six models is then ~1/4 as long.
SMOKE = dataclasses.replace(rp.SCALES["smoke"], eval_steps=30)


def test_claim_verdict_rule():
    c = lambda lo, hi: {"ci95": [lo, hi], "diff": (lo + hi) / 2}
    assert rp.claim_verdict([c(0.1, 0.3), c(0.01, 0.2)]) == "reproduced"
    assert rp.claim_verdict([c(0.1, 0.3), c(-0.1, 0.2)]) == "mixed"
    assert rp.claim_verdict([c(-0.1, 0.3), c(-0.3, -0.1)]) == "not reproduced"
    assert (
        rp.claim_verdict([{"ci95": [None, None], "diff": None}]) == "not reproduced"
    )  # undefined CI is a tie
    assert rp.claim_verdict([]) == "not run"
    # an attention contrast wins only above its nulls' CIs; without a null it cannot win
    a = lambda lo, hi, null_hi: {**c(lo, hi), "null_hi": null_hi}
    assert rp.claim_verdict([a(0.3, 0.5, 0.2)]) == "reproduced"
    assert rp.claim_verdict([a(0.3, 0.5, 0.4)]) == "not reproduced"  # above 0, not above the null
    assert rp.claim_verdict([a(0.3, 0.5, None)]) == "not reproduced"
    assert rp._outcome(a(-0.5, -0.3, 0.1)) == "loss"


def _independent_verdict(comps):
    """The documented rule, re-implemented from the JSON numbers only."""
    if not comps:
        return "not run"

    def win(c):
        lo, hi = c["ci95"]
        if lo is None or hi is None or lo <= 0:
            return False
        return "null_hi" not in c or (
            c["null_hi"] is not None and lo > c["null_hi"]
        )  # attention: beat the nulls

    wins = sum(1 for c in comps if win(c))
    return "reproduced" if wins == len(comps) else ("not reproduced" if wins == 0 else "mixed")


def _mtimes(root):
    return {
        os.path.join(r, f): os.stat(os.path.join(r, f)).st_mtime_ns
        for r, _, fs in os.walk(root)
        for f in fs
    }


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("repro") / "smoke")
    logs = []
    r = rp.run(SMOKE, out, ["pick"], progress=False, log=logs.append, video=1)
    return out, r, logs


def test_smoke_pipeline_artifacts_and_verdicts(smoke):
    out, r, _ = smoke
    assert r["finished"] and all(s["status"] == "ran" for s in r["stages"])
    names = [s["stage"] for s in r["stages"]]
    assert names[0] == "pick/demos" and names[-1] == "report"
    # one gaze network per seed, then 3 models x seeds 0, 1 on it
    assert [n for n in names if "/train/gaze" in n] == ["pick/train/gaze_s0", "pick/train/gaze_s1"]
    assert len([n for n in names if "/train/" in n]) == 8
    assert [n for n in names if "/evaluate/" in n] == ["pick/evaluate/all"]  # one shared program
    assert os.path.isfile(os.path.join(out, "data", "pick.h5"))
    for m in ("transformer", "baseline", "baseline_gap"):
        for s in (0, 1):
            info = json.load(
                open(os.path.join(out, "runs", "pick", f"{m}_s{s}", "train_done.json"))
            )
            assert info["step"] == 4 and info["model"] == m and info["seed"] == s
            assert info["parts"] == "policy" and info["gaze_from"].endswith(f"gaze_s{s}")
    st, _ = train.restore_checkpoint(
        os.path.join(out, "runs", "pick", "baseline_s1"), which="latest"
    )
    gz, _ = train.restore_checkpoint(os.path.join(out, "runs", "pick", "gaze_s1"), which="latest")
    for a, b in zip(jax.tree.leaves(st["params"]["gaze"]), jax.tree.leaves(gz["params"]["gaze"])):
        np.testing.assert_array_equal(a, b)
    ev = os.path.join(out, "eval", "pick", "all")
    assert {"results.json", "episodes.jsonl", "summary.md", "success.png", "videos"} <= set(
        os.listdir(ev)
    )
    labels = [f"{m}_s{s}" for m in ("transformer", "baseline", "baseline_gap") for s in (0, 1)]
    assert sorted(os.listdir(os.path.join(ev, "videos"))) == sorted(
        f"{lb}_ep0000.mp4" for lb in labels
    )
    res = json.load(open(os.path.join(ev, "results.json")))
    assert [m["label"] for m in res["models"]] == labels
    assert res["num_episodes"] == 4 and res["wall_time"]["programs_compiled"] == 1
    assert res["steps"] == SMOKE.eval_steps  # the scale's episode length reached the evaluator
    for m in res["models"]:  # every model ran (its own params) on the same episodes
        assert m["num_episodes"] == 4 and m["checkpoint_step"] == 4
    for s in (0, 1):
        a = os.path.join(out, "attention", f"pick_s{s}")
        assert sorted(os.listdir(a)) == [
            "attention.json",
            "attention_by_subtask.png",
            "attention_time_series.png",
        ]
    assert os.path.isfile(os.path.join(out, "RESULTS_figures", "pick_success.png"))
    md = open(r["results"]).read()
    data = json.load(open(r["json"]))
    assert r["results"] == os.path.join(out, "RESULTS.md")
    assert "](RESULTS_figures/pick_success.png)" in md
    # every claim's verdict follows from its comparisons (recomputed here from the JSON numbers)
    for key, claim in data["claims"].items():
        v = _independent_verdict(claim["comparisons"])
        assert claim["verdict"] == v
        assert f"**Claim ({key}) {v}**" in md
    a = data["claims"]["a"]["comparisons"]
    assert len(a) == 2 * 2 * 2  # apple/orange x baseline/baseline_gap x seeds
    wins = sum(1 for c in a if c["ci95"][0] > 0)
    assert f"{wins} of 8 paired comparisons" in md
    t0 = res["models"][0]["subtasks"]["apple"]
    assert f"| transformer_s0 | {100 * t0['success_rate']:.1f}% [" in md
    assert "no numbers in the tex" in md and "Smoke scale" in md
    assert data["claims"]["b"]["verdict"] == "not run"  # BoxPush is not in the smoke run
    assert data["claims"]["c2"]["verdict"] == "not run"
    d = data["claims"]["d"]["comparisons"]
    assert len(d) == 2  # ONE Pick contrast x 2 seeds, each with its two parts and both nulls
    assert all(
        len(c["parts"]) == 2 and set(c["nulls"]) == {"random_init", "shuffled_boundaries"}
        for c in d
    )
    assert "null: random init" in md and "null: shuffled boundaries" in md


def _rewrite_eval(ev_dir, success):
    """Replace the per-episode successes (label -> (N, S) bool) in episodes.jsonl and the rates in
    results.json, as another evaluation would have written them."""
    recs = [json.loads(x) for x in open(os.path.join(ev_dir, "episodes.jsonl"))]
    idx = {}
    for r in recs:
        i = idx[r["model"]] = idx.get(r["model"], -1) + 1
        for j, k in enumerate(r["subtasks"]):
            r["subtasks"][k]["success"] = bool(success[r["model"]][i, j])
    with open(os.path.join(ev_dir, "episodes.jsonl"), "w") as f:
        f.write("".join(json.dumps(r) + "\n" for r in recs))
    res = json.load(open(os.path.join(ev_dir, "results.json")))
    for m in res["models"]:
        s = success[m["label"]]
        for j, k in enumerate(m["subtasks"]):
            n = int(s[:, j].sum())
            m["subtasks"][k] = {
                "success_rate": n / len(s),
                "successes": n,
                "ci95": list(stats.wilson_interval(n, len(s))),
            }
    json.dump(res, open(os.path.join(ev_dir, "results.json"), "w"))


def test_report_is_derived_from_the_numbers(smoke, tmp_path):
    """Render the report on a copy of the smoke outputs whose numbers were changed: the tables,
    paired differences and verdicts move with them (nothing in RESULTS.md is fixed text)."""
    out, _, _ = smoke
    cp = str(tmp_path / "copy")
    shutil.copytree(out, cp)
    ev = os.path.join(cp, "eval", "pick", "all")
    n = 4
    rng = np.random.default_rng(0)
    success = {}
    for m in ("transformer", "baseline", "baseline_gap"):
        for s in (0, 1):
            success[f"{m}_s{s}"] = (
                np.ones((n, 2), bool) if m == "transformer" else rng.random((n, 2)) < 0.25
            )
    success["baseline_s1"][:] = False
    _rewrite_eval(ev, success)
    scale = SMOKE
    md, data = rp.build_report(scale, cp, ["pick"], [])
    comps = data["claims"]["a"]["comparisons"]
    for c in comps:  # every paired difference is the one of the rewritten episodes
        opp = success[f"{c['vs']}_s{c['seed']}"][:, 0 if c["what"].startswith("apple") else 1]
        ref = stats.paired_difference(
            success[f"transformer_s{c['seed']}"][:, 0 if c["what"].startswith("apple") else 1], opp
        )
        assert c["diff"] == pytest.approx(ref["diff"]) and c["ci95"] == pytest.approx(
            list(ref["ci95"])
        )
        assert f"| {c['vs']} | {c['seed']} | {c['what']} | {100 * c['diff']:.1f}% [" in md
    assert data["claims"]["a"]["verdict"] == _independent_verdict(comps)
    assert f"**Claim (a) {_independent_verdict(comps)}**" in md
    wins = sum(1 for c in comps if c["ci95"][0] > 0)
    assert f"{wins} of 8 paired comparisons" in md
    assert "| transformer_s0 | 100.0% [" in md and "| baseline_s1 | 0.0% [" in md
    # all-win numbers give 'reproduced' (n large enough for CIs above 0)
    n = 64
    for k in success:
        success[k] = (
            np.ones((n, 2), bool) if k.startswith("transformer") else np.zeros((n, 2), bool)
        )
    recs = [json.loads(x) for x in open(os.path.join(ev, "episodes.jsonl"))]
    big = []
    for lb in success:
        r0 = next(r for r in recs if r["model"] == lb)
        big += [dict(r0, episode=i, initial_position=f"random:{i}") for i in range(n)]
    with open(os.path.join(ev, "episodes.jsonl"), "w") as f:
        f.write("".join(json.dumps(r) + "\n" for r in big))
    _rewrite_eval(ev, success)
    # the full scale evaluates one model per stage (eval/pick/<model>/): split the files that way
    res = json.load(open(os.path.join(ev, "results.json")))
    recs = [json.loads(x) for x in open(os.path.join(ev, "episodes.jsonl"))]
    for g, labels in rp.eval_groups(rp.SCALES["full"], "pick"):
        d = rp.Paths(cp, rp.Unit("pick")).eval(g)
        os.makedirs(d)
        keep = {lb for _, _, lb in labels}
        json.dump(
            dict(res, models=[m for m in res["models"] if m["label"] in keep]),
            open(os.path.join(d, "results.json"), "w"),
        )
        with open(os.path.join(d, "episodes.jsonl"), "w") as f:
            f.write("".join(json.dumps(r) + "\n" for r in recs if r["model"] in keep))
    shutil.rmtree(ev)
    md, data = rp.build_report(rp.SCALES["full"], cp, ["pick"], [])
    assert data["claims"]["a"]["verdict"] == "reproduced" and "**Claim (a) reproduced**" in md
    assert "8 of 8 paired comparisons" in md and "Full scale" in md
    assert "| baseline_gap_s1 | 0.0% [" in md and "| transformer_s1 | 100.0% [" in md


def _fake_unit_eval(ev_dir, labels, sub, success, n):
    os.makedirs(ev_dir, exist_ok=True)
    models, recs = [], []
    for lb in labels:
        k = int(success[lb].sum())
        models.append(
            {
                "label": lb,
                "subtasks": {
                    sub: {
                        "success_rate": k / n,
                        "successes": k,
                        "ci95": list(stats.wilson_interval(k, n)),
                    }
                },
                "all": {
                    "success_rate": k / n,
                    "successes": k,
                    "ci95": list(stats.wilson_interval(k, n)),
                },
                "metrics": {},
                "checkpoint_step": 7,
                "programmed": {"release": {"fired": 1}},
            }
        )
        recs += [
            {
                "model": lb,
                "episode": i,
                "initial_position": f"random:{i}",
                "subtasks": {sub: {"success": bool(success[lb][i])}},
                "metrics": {},
            }
            for i in range(n)
        ]
    json.dump(
        {
            "models": models,
            "num_episodes": n,
            "steps": 30,
            "device": {"platform": "cpu", "count": 1},
            "initial_positions": {"source": "random", "seed": 1000, "distinct": n},
            "programmed_switches": {"release": True},
        },
        open(os.path.join(ev_dir, "results.json"), "w"),
    )
    with open(os.path.join(ev_dir, "episodes.jsonl"), "w") as f:
        f.write("".join(json.dumps(r) + "\n" for r in recs))


def test_knot_tying_subtask_units_merge_into_one_table(tmp_path):
    """KnotTying: four per-subtask evaluations -> one table with a column per subtask and the
    paired comparisons of each subtask (claim c2), read from the files only."""
    out, n = str(tmp_path), 20
    rng = np.random.default_rng(1)
    scale = rp.SCALES["smoke"]
    labels = [lb for _, _, lb in rp.labels_for("knot_tying")]
    truth = {}
    for u in rp.units_for("knot_tying"):
        truth[u.subtask] = {
            lb: rng.random(n) < (0.8 if lb.startswith("transformer") else 0.3) for lb in labels
        }
        _fake_unit_eval(rp.Paths(out, u).eval("all"), labels, u.subtask, truth[u.subtask], n)
    nb = rp.task_numbers(scale, out, "knot_tying")
    assert nb["subtasks"] == list(rp.KNOT_SUBTASKS)
    assert len(nb["comparisons"]) == 4 * 2  # subtasks x seeds vs baseline
    for c in nb["comparisons"]:
        sub = c["what"].split(" ")[0]
        ref = stats.paired_difference(
            truth[sub][f"transformer_s{c['seed']}"], truth[sub][f"baseline_s{c['seed']}"]
        )
        assert c["diff"] == pytest.approx(ref["diff"])
    for lb in labels:
        for sub in rp.KNOT_SUBTASKS:
            assert nb["models"][lb]["subtasks"][sub]["successes"] == int(truth[sub][lb].sum())
    # the Paths of a subtask unit keep the subtask apart
    p = rp.Paths(out, rp.Unit("knot_tying", "grasp"))
    assert p.data.endswith(os.path.join("data", "knot_tying", "grasp.h5"))
    assert os.path.join("runs", "knot_tying", "grasp", "transformer_s1") in p.run("transformer", 1)
    assert rp.Unit("knot_tying", "grasp").task_overrides == {
        "init_subtask": "grasp",
        "last_subtask": "grasp",
    }
    # a model evaluated on other initial positions is refused (paired comparisons need the same ones)
    ev = rp.Paths(out, rp.Unit("knot_tying", "pull_out")).eval("all")
    recs = [json.loads(x) for x in open(os.path.join(ev, "episodes.jsonl"))]
    recs[-1]["initial_position"] = "random:999"
    with open(os.path.join(ev, "episodes.jsonl"), "w") as f:
        f.write("".join(json.dumps(r) + "\n" for r in recs))
    with pytest.raises(rp.ReproduceError, match="same initial positions"):
        rp.task_numbers(scale, out, "knot_tying")


def test_short_scale_runs_one_seed_and_compares_it(tmp_path):
    """The one-call GPU scale trains seed 0 only: its stages, paired comparisons and the note that
    says what it is not evidence of all follow scale.seeds."""
    sc = rp.SCALES["short"]
    assert sc.seeds == (0,) and sc.demo_compression == "none" and sc.attention_offline
    names = [n for n, _, _ in rp.stages(sc, str(tmp_path), ["pick"], False)]
    assert names == [
        "pick/demos",
        "pick/train/gaze_s0",
        "pick/train/transformer_s0",
        "pick/train/baseline_s0",
        "pick/train/baseline_gap_s0",
        "pick/evaluate/all",
        "pick/attention/transformer_s0",
    ]
    n, rng = 30, np.random.default_rng(2)
    labels = [lb for _, _, lb in rp.labels_for("pick", sc.seeds)]
    truth = {lb: rng.random(n) < (0.7 if lb.startswith("transformer") else 0.4) for lb in labels}
    _fake_unit_eval(rp.Paths(str(tmp_path), rp.Unit("pick")).eval("all"), labels, "apple", truth, n)
    nb = rp.task_numbers(sc, str(tmp_path), "pick")
    assert sorted((c["vs"], c["seed"]) for c in nb["comparisons"]) == [
        ("baseline", 0),
        ("baseline_gap", 0),
    ]
    ref = stats.paired_difference(truth["transformer_s0"], truth["baseline_gap_s0"])
    got = [c for c in nb["comparisons"] if c["vs"] == "baseline_gap"][0]
    assert got["diff"] == pytest.approx(ref["diff"])


def test_rerun_skips_completed_stages(smoke):
    out, _, _ = smoke
    before = _mtimes(out)
    logs = []
    r = rp.run(SMOKE, out, ["pick"], progress=False, log=logs.append)
    assert all(s["status"].startswith("skipped") for s in r["stages"]), r["stages"]
    assert _mtimes(out) == before  # nothing rewritten
    # remove one stage's outputs: only that stage and the report run again
    shutil.rmtree(os.path.join(out, "attention", "pick_s1"))
    r = rp.run(SMOKE, out, ["pick"], progress=False, log=logs.append)
    ran = [s["stage"] for s in r["stages"] if s["status"] == "ran"]
    assert ran == ["pick/attention/transformer_s1", "report"]
    assert re.search(r"\| pick/attention/transformer_s1 \| ran \|", open(r["results"]).read())
    # a time budget that is already spent starts nothing and writes no report
    shutil.rmtree(os.path.join(out, "attention", "pick_s1"))
    os.remove(r["results"])
    r = rp.run(SMOKE, out, ["pick"], progress=False, log=logs.append, max_seconds=0.0)
    assert not r["finished"] and not os.path.exists(os.path.join(out, "RESULTS.md"))
    assert any(x.startswith("[stop]") for x in logs)


def test_bad_arguments_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(
        "XLA_FLAGS", raising=False
    )  # main() sets it for smoke; restored after the test
    assert rp.main(["--scale", "smoke", "--tasks", "pik", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "task 'pik' is not available" in err[0]
    assert not os.path.exists(tmp_path / "o")
    assert rp.FAST_COMPILE_XLA_FLAGS in os.environ["XLA_FLAGS"]
    assert rp.main(["--scale", "smoke", "--video", "-1", "--out", str(tmp_path / "o")]) == 2
    assert "--video must be >= 0" in capsys.readouterr().err


def test_one_call_full_pick_stages_and_resume_from(tmp_path):
    """--scale full --tasks pick --models transformer --seeds 0: one model, the paper's global batch;
    a work directory copied back with --resume-from skips what it finished, demos included."""
    sc = rp.customise(rp.SCALES["full"], ["transformer"], ["0"], ["train.max_steps=5000"])
    assert sc.global_batch == 512 and sc.train_overrides == {"train.max_steps": "5000"}
    names = [n for n, _, _ in rp.stages(sc, str(tmp_path / "a"), ["pick"], False)]
    assert names == [
        "pick/demos",
        "pick/train/gaze_s0",
        "pick/train/transformer_s0",
        "pick/evaluate/transformer",
        "pick/attention/transformer_s0",
    ]
    cfg = rp.train_config(sc, rp.Unit("pick"), "transformer", 0, str(tmp_path / "d.h5"))
    assert (
        cfg.train.batch_size_per_device * jax.device_count() == 512 and cfg.train.max_steps == 5000
    )
    # the CPU scale: one gaze network of 6,000 steps, policies of the cpu config's 12,000 on it
    cpu, unit = rp.SCALES["cpu"], rp.Unit("pick")
    g = rp.gaze_config(cpu, unit, 0, str(tmp_path / "d.h5"))
    pol = rp.policy_config(cpu, rp.Paths(str(tmp_path / "c"), unit), "baseline", 0)
    assert (g.train.parts, g.train.max_steps, g.train.eval_every) == ("gaze", 6000, 0)
    assert (pol.train.parts, pol.train.max_steps, pol.model.name) == ("policy", 12000, "baseline")
    assert pol.train.gaze_from == str(tmp_path / "c" / "runs" / "pick" / "gaze_s0")
    with pytest.raises(rp.ReproduceError, match="--models"):
        rp.customise(sc, ["mlp"])
    with pytest.raises(rp.ReproduceError, match="KEY=VALUE"):
        rp.customise(sc, train_sets=["train.max_steps"])
    # a finished training copied back: the demos are not generated again, the evaluation still runs
    src = tmp_path / "back"
    p = rp.Paths(str(src), rp.Unit("pick"))
    os.makedirs(p.run("transformer", 0))
    open(p.train_done("transformer", 0), "w").write("{}")
    os.makedirs(p.attention(0))
    open(os.path.join(p.attention(0), "attention.json"), "w").write("{}")
    out = tmp_path / "b"
    os.makedirs(out / "runs")
    assert rp.resume_from(str(src), str(out)) == 2
    assert rp.resume_from(str(src), str(out)) == 0  # nothing replaced
    todo = [
        n for n, done, _ in rp.stages(sc, str(out), ["pick"], False) if not os.path.exists(done)
    ]
    assert todo == ["pick/evaluate/transformer"]


def test_knot_tying_one_policy_unit_and_its_claim(tmp_path):
    """KnotTying as one task: a full-episode unit beside the four subtask units (its config trains on
    every step, its task is the whole range), reported as its own section with claim c3."""
    out, n = str(tmp_path), 20
    rng = np.random.default_rng(2)
    scale = rp.SCALES["smoke"]
    full = rp.Unit("knot_tying", rp.KNOT_FULL)
    assert rp.units_for("knot_tying")[-1] == full and full.task_overrides == {}
    assert rp.unit_task(full).config.init_subtask == "pick_up"
    # a unit's run config builds the unit's task (its learning curve runs on it)
    for u in rp.units_for("knot_tying") + rp.units_for("pick"):
        ucfg = rp.train_config(scale, u, "transformer", 0, str(tmp_path / "k.h5"))
        assert run_task(ucfg).config == rp.unit_task(u).config, u
    cfg = rp.train_config(scale, full, "baseline", 0, str(tmp_path / "k.h5"))
    assert (
        cfg.dataset.subtask is None
        and cfg.dataset.name == "knot_tying/full"
        and cfg.model.name == "baseline"
    )
    labels = [lb for _, _, lb in rp.labels_for("knot_tying")]
    for u in rp.units_for("knot_tying"):
        sub = u.subtask if u.subtask != rp.KNOT_FULL else "pick_up"
        good = {lb: rng.random(n) < (0.9 if lb.startswith("transformer") else 0.2) for lb in labels}
        _fake_unit_eval(rp.Paths(out, u).eval("all"), labels, sub, good, n)
    nb = rp.one_policy_numbers(scale, out)
    assert (
        nb["task"] == rp.KNOT_ONE and len(nb["comparisons"]) == 2
    )  # one subtask in the fake, x 2 seeds
    assert [c["what"] for c in rp.task_numbers(scale, out, "knot_tying")["comparisons"]].count(
        "pick_up success"
    ) == 2
    assert "c3" in rp.CLAIMS and rp.CLAIMS["c3"][0] == rp.KNOT_ONE
