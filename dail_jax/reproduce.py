"""The paper's experiments end to end, stage by stage and resumable (issue 7, docs/RESULTS.md).

    demos -> train (transformer, baseline [+ baseline_gap on Pick]) x seeds (0, 1)
          -> evaluate every model on the SAME initial positions -> attention -> RESULTS.md

Every stage writes its outputs atomically and is skipped when they exist, so the full scale can
be run in 10-minute calls (a killed training resumes from its latest checkpoint, see train.py).
Verdicts are computed from the numbers by ``claim_verdict`` (never written by hand): a paired
comparison is a *win* when its 95% CI lies above 0 in the paper's direction, a *loss* when below,
a *tie* otherwise; a claim is ``reproduced`` when every comparison is a win, ``not reproduced``
when none is, ``mixed`` otherwise.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import time

import numpy as np

from dail_jax import stats

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEEDS = (0, 1)
EVAL_SEED = 1000  # sampler seed of the evaluation initial positions (disjoint from demo seeds 0..)

# The paper's numbers. Only BoxPush has numbers in the tex (Table II, medians of 24 trials); the
# success rates of Pick, ChangeHands and KnotTying are bar charts whose values are not in the text.
PAPER = {
    "pick": {"trials": 24, "numbers": None,
             "text": "Fig. 9 (bar chart, 24 trials): Transformer above baseline and baseline-GAP on apple and orange; "
                     "no numbers in the tex"},
    "box_push": {"trials": 24, "numbers": {
        "baseline": {"orientation_error_deg": 9.57, "top_left_error_mm": 35.7, "top_right_error_mm": 36.4},
        "transformer": {"orientation_error_deg": 1.99, "top_left_error_mm": 21.3, "top_right_error_mm": 12.2}},
        "text": "Table II (median of 24 trials)"},
    "change_hands": {"trials": 24, "numbers": None,
                     "text": "Fig. 11 (bar chart, 24 trials, seeds 0 and 1): Transformer 'achieved a high success rate'; "
                             "no numbers in the tex"},
    "knot_tying": {"trials": 12, "numbers": None,
                   "text": "Fig. 12 (bar chart, 12 trials): Transformer above baseline; the text gives the Transformer's "
                           "failures: 1 at PickUp, 3 at Grasp, 3 at ReleaseAndPick"},
}
CLAIMS = {
    "a": ("pick", "the Transformer has higher Pick subtask success than the baseline and baseline-GAP"),
    "b": ("box_push", "the Transformer has lower BoxPush orientation and corner errors than the baseline"),
    "c": ("change_hands", "the Transformer has higher ChangeHands subtask success than the baseline"),
    "c2": ("knot_tying", "the Transformer has higher KnotTying subtask success than the baseline"),
    "d": (None, "attention goes to the working arm (Pick: left while picking the apple, right while picking "
                "the orange) and to the image while pushing the box (BoxPush)"),
}


class ReproduceError(ValueError):
  """Bad arguments; one line."""


@dataclasses.dataclass(frozen=True)
class Scale:
  name: str
  tasks: tuple
  num_demos: dict | None  # None = the paper's counts
  image_size: int
  demo_batch: int
  config_arg: str  # appended to experiments/configs/<task>.py: ('' = paper config, 'smoke')
  train_overrides: dict
  eval_episodes: int
  eval_steps: int | None
  attention_episodes: int
  attention_offline: bool


SCALES = {
    # CPU, minutes: 64 px (the smoke model's size), 8 demos, 4 train steps, 4 worlds, offline attention.
    "smoke": Scale("smoke", ("pick",), {"pick": 8, "box_push": 8, "change_hands": 8}, 64, 8, "smoke",
                   {"train.max_steps": 4, "train.progress": False}, 4, None, 2, True),
    # GPU: the paper's demo counts, 256 px, paper configs (RAdam lr 1e-5, 100 epochs), 1024 worlds.
    "full": Scale("full", ("pick", "box_push", "change_hands"), None, 256, 64, "", {}, 1024, None, 256, False),
}


def models_for(task: str) -> tuple:
  return ("transformer", "baseline", "baseline_gap") if task == "pick" else ("transformer", "baseline")


# ------------------------------------------------------------------------------------- utils

def _atomic_write(path: str, text: str) -> None:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=os.path.dirname(os.path.abspath(path)))
  with os.fdopen(fd, "w") as f:
    f.write(text)
  os.replace(tmp, path)


def _json(path: str, obj) -> None:
  _atomic_write(path, json.dumps(_clean(obj), indent=1))


def _clean(x):
  if isinstance(x, dict):
    return {str(k): _clean(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_clean(v) for v in x]
  if isinstance(x, (float, np.floating)):
    return float(x) if math.isfinite(float(x)) else None
  if isinstance(x, np.integer):
    return int(x)
  if isinstance(x, np.bool_):
    return bool(x)
  return x


class Paths:
  def __init__(self, out: str, task: str):
    self.out = out
    self.task = task
    self.data = os.path.join(out, "data", f"{task}.h5")
    self.eval = os.path.join(out, "eval", task)
    self.attention = lambda seed: os.path.join(out, "attention", f"{task}_s{seed}")

  def run(self, model, seed):
    return os.path.join(self.out, "runs", self.task, f"{model}_s{seed}")

  def train_done(self, model, seed):
    return os.path.join(self.run(model, seed), "train_done.json")


# ------------------------------------------------------------------------------------ stages

def stage_demos(scale: Scale, p: Paths, progress: bool) -> dict:
  from dail_jax import demos, tasks
  num = (scale.num_demos or {}).get(p.task) or tasks.PAPER_DEMO_COUNTS.get(p.task, 100)
  s = demos.generate(p.task, int(num), p.data, batch_size=scale.demo_batch, image_size=scale.image_size,
                     seed=0, progress=progress)
  return {"line": s.line()}


def train_config(scale: Scale, task: str, model: str, seed: int, data_path: str):
  from dail_jax.config import load_config, set_override
  arg = ",".join(x for x in (scale.config_arg, model) if x)
  cfg = load_config(os.path.join(ROOT, "experiments", "configs", f"{task}.py:{arg}"))
  set_override(cfg, "dataset.path", os.path.abspath(data_path))
  set_override(cfg, "seed", str(seed))
  for k, v in scale.train_overrides.items():
    set_override(cfg, k, str(v))
  return cfg


def stage_train(scale: Scale, p: Paths, model: str, seed: int, progress: bool) -> dict:
  from dail_jax import train
  cfg = train_config(scale, p.task, model, seed, p.data)
  if not progress:
    with cfg.unlocked():
      cfg.train.progress = False
  t0 = time.perf_counter()
  summary = train.run(cfg, p.run(model, seed))
  info = {"model": model, "seed": seed, "step": int(summary["step"]), "seconds": time.perf_counter() - t0,
          "lr": float(cfg.optim.lr), "optimizer": str(cfg.optim.name), "batch_size": int(cfg.train.batch_size_per_device),
          "num_epochs": int(cfg.train.num_epochs), "max_steps": int(cfg.train.max_steps),
          "val_loss": (summary.get("val") or {}).get("loss"), "best_step": summary.get("best_step")}
  _json(p.train_done(model, seed), info)
  return info


def labels_for(task: str):
  return [(m, s, f"{m}_s{s}") for m in models_for(task) for s in SEEDS]


def stage_evaluate(scale: Scale, p: Paths, progress: bool) -> dict:
  from dail_jax import tasks
  from dail_jax.evaluation import inputs, run
  task = tasks.get_task(p.task)
  policies = []
  for m, s, label in labels_for(p.task):
    ck = inputs.load_checkpoint(p.run(m, s), p.task, m)
    policies.append(run.Policy("model", label, ck))
  n = int(scale.eval_episodes)
  starts, seeds = inputs.random_starts(task, EVAL_SEED, n)
  sources = [f"random:{int(x)}" for x in seeds]
  results, records, recs = run.evaluate(task, policies, starts, seeds, steps=scale.eval_steps, progress=progress,
                                        sources=sources, seed=EVAL_SEED,
                                        initial_positions={"source": "random", "seed": EVAL_SEED, "distinct": n})
  run.write_outputs(p.eval, task, results, records, recs)
  return {"num_episodes": n}


def stage_attention(scale: Scale, p: Paths, seed: int, progress: bool) -> dict:
  from dail_jax import attention_analysis as aa
  from dail_jax import tasks
  from dail_jax.evaluation import inputs
  ck = inputs.load_checkpoint(p.run("transformer", seed), p.task, "transformer")
  n = int(scale.attention_episodes)
  if scale.attention_offline:
    col = aa.collect_offline(p.task, ck, p.data, n, progress=progress)
  else:
    task = tasks.get_task(p.task)
    starts, seeds = inputs.random_starts(task, EVAL_SEED, n)
    col = aa.collect_closed_loop(task, ck, starts, [f"random:{int(x)}" for x in seeds], progress=progress)
  res = aa.analyse(col)
  res["checkpoint"] = ck["path"]
  aa.write_outputs(res, p.attention(seed))
  return {"mode": res["mode"], "episodes": res["num_episodes_used"]}


# ---------------------------------------------------------------------------------- analysis

def _episodes(eval_dir: str) -> dict:
  """label -> list of episode records (same order = same initial positions)."""
  out = {}
  with open(os.path.join(eval_dir, "episodes.jsonl")) as f:
    for line in f:
      r = json.loads(line)
      out.setdefault(r["model"], []).append(r)
  return out


def _outcome(c: dict) -> str:
  lo, hi = c["ci95"]
  if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)):
    return "tie"
  return "win" if lo > 0 else ("loss" if hi < 0 else "tie")


def claim_verdict(comparisons: list) -> str:
  """comparisons: dicts with ci95 oriented so that > 0 is the paper's direction."""
  if not comparisons:
    return "not run"
  o = [_outcome(c) for c in comparisons]
  if all(x == "win" for x in o):
    return "reproduced"
  if not any(x == "win" for x in o):
    return "not reproduced"
  return "mixed"


def task_numbers(task_name: str, eval_dir: str) -> dict:
  """Per-model rates/metrics and the paper-direction paired comparisons for one task."""
  from dail_jax import tasks
  from dail_jax.evaluation.report import task_metric_names
  task = tasks.get_task(task_name)
  subs = list(task.subtask_names)
  eps = _episodes(eval_dir)
  res = json.load(open(os.path.join(eval_dir, "results.json")))
  models = {m["label"]: {"subtasks": m["subtasks"], "all": m["all"], "metrics": m["metrics"],
                         "checkpoint_step": m["checkpoint_step"]} for m in res["models"]}
  comps = []
  metric_names = list(task_metric_names(task))
  for opp in models_for(task_name)[1:]:
    for seed in SEEDS:
      a, b = eps[f"transformer_s{seed}"], eps[f"{opp}_s{seed}"]
      if metric_names:  # lower error is better: baseline - transformer > 0
        for m in metric_names:
          va = np.array([np.nan if r["metrics"].get(m) is None else r["metrics"][m] for r in a], float)
          vb = np.array([np.nan if r["metrics"].get(m) is None else r["metrics"][m] for r in b], float)
          d = stats.bootstrap_median_diff(vb, va, seed=seed)
          comps.append({"vs": opp, "seed": seed, "what": f"median {m}", "kind": "median_diff",
                        "diff": d["diff"], "ci95": d["ci95"]})
      else:
        for k in subs:
          sa = np.array([r["subtasks"][k]["success"] for r in a])
          sb = np.array([r["subtasks"][k]["success"] for r in b])
          d = stats.paired_difference(sa, sb)
          comps.append({"vs": opp, "seed": seed, "what": f"{k} success", "kind": "rate_diff",
                        "diff": d["diff"], "ci95": d["ci95"], "a_only": d["a_only"], "b_only": d["b_only"]})
  return {"task": task_name, "subtasks": subs, "num_episodes": res["num_episodes"], "steps": res["steps"],
          "initial_positions": res["initial_positions"], "device": res["device"], "models": models,
          "comparisons": _clean(comps), "metric_names": metric_names}


def attention_numbers(out: str, task_name: str) -> list:
  comps = []
  for seed in SEEDS:
    path = os.path.join(Paths(out, task_name).attention(seed), "attention.json")
    if not os.path.exists(path):
      continue
    a = json.load(open(path))
    for c in a["contrasts"]:
      comps.append({"task": task_name, "seed": seed, "what": c["name"], "kind": "z_diff", "diff": c["mean"],
                    "ci95": c["ci95"], "n": c["n"], "mode": a["mode"]})
  return comps


# ------------------------------------------------------------------------------------ report

def _pct(x):
  return "n/a" if x is None else f"{100 * x:.1f}%"


def _num(x, f="{:.2f}"):
  return "n/a" if x is None else f.format(x)


def _ci_str(c, pct):
  lo, hi = c["ci95"]
  fmt = _pct if pct else _num
  return f"{fmt(c['diff'])} [{fmt(lo)}, {fmt(hi)}]"


def claim_sentence(key: str, comps: list) -> str:
  task, text = CLAIMS[key]
  v = claim_verdict(comps)
  if not comps:
    return f"**Claim ({key}) not run**: {text} — no {task or 'attention'} results in this run."
  o = [_outcome(c) for c in comps]
  pct = comps[0]["kind"] == "rate_diff"
  best = max(comps, key=lambda c: -1e9 if c["diff"] is None else c["diff"])
  worst = min(comps, key=lambda c: 1e9 if c["diff"] is None else c["diff"])
  desc = lambda c: (f"{c['what']} vs {c['vs']} seed {c['seed']}" if "vs" in c
                    else f"{c['task']} {c['what']} seed {c['seed']}")
  return (f"**Claim ({key}) {v}**: {text} — {o.count('win')} of {len(o)} paired comparisons have a 95% CI "
          f"above 0 in the paper's direction, {o.count('loss')} below, {o.count('tie')} include 0 "
          f"(largest {desc(best)}: {_ci_str(best, pct)}; smallest {desc(worst)}: {_ci_str(worst, pct)}).")


def build_report(scale: Scale, out: str, task_names, stage_log: list, json_name: str = "RESULTS.json"
                 ) -> tuple[str, dict]:
  numbers = {t: task_numbers(t, Paths(out, t).eval) for t in task_names}
  train_info = {}
  for t in task_names:
    for m, s, label in labels_for(t):
      train_info[f"{t}/{label}"] = json.load(open(Paths(out, t).train_done(m, s)))
  att = [c for t in task_names for c in attention_numbers(out, t)]
  claims = {}
  for key, (task, _) in CLAIMS.items():
    comps = att if key == "d" else (numbers[task]["comparisons"] if task in numbers else [])
    claims[key] = {"verdict": claim_verdict(comps), "comparisons": comps, "sentence": claim_sentence(key, comps)}
  L = [f"# Reproduction results ({scale.name} scale)", "",
       "Generated by `python -m experiments.reproduce --scale " + scale.name + "` from the numbers in "
       f"`{json_name}` beside this file; the verdicts are computed, not written by hand (rule: a paired "
       "comparison counts as a win when its 95% CI is above 0 in the paper's direction; a claim is *reproduced* "
       "when all its comparisons are wins, *not reproduced* when none is, *mixed* otherwise).", ""]
  if scale.name == "smoke":
    L += ["**Smoke scale: this exercises the pipeline, it is not evidence about the paper.** The models are "
          f"trained for {scale.train_overrides.get('train.max_steps')} steps on {scale.image_size}-px images of "
          "a handful of demonstrations, so near-zero success and 'not reproduced' verdicts are expected.", ""]
  if scale.name == "full":
    L += ["Full scale: paper demonstration counts, 256-px images, the paper's training configs, "
          f"{scale.eval_episodes} evaluation initial positions per task.", ""]
  L += ["## Claims", ""] + [claims[k]["sentence"] for k in CLAIMS] + [""]
  L += ["## Training budgets", "", "| task/model | optimizer | lr | batch/device | epochs | max steps | steps run | val loss |",
        "|---|---|---|---|---|---|---|---|"]
  for k, v in train_info.items():
    L.append(f"| {k} | {v['optimizer']} | {v['lr']:g} | {v['batch_size']} | {v['num_epochs']} | "
             f"{v['max_steps'] or '-'} | {v['step']} | {_num(v['val_loss'], '{:.4g}')} |")
  L.append("")
  for t, nb in numbers.items():
    ip = nb["initial_positions"]
    L += [f"## {t}", "", f"Paper: {PAPER[t]['text']}.", "",
          f"Ours: {nb['num_episodes']} episodes from {ip.get('distinct')} distinct {ip.get('source')} initial "
          f"positions (sampler seed {ip.get('seed')}), the same for every model; {nb['steps']} control steps; "
          f"device {nb['device']['platform']} x{nb['device']['count']}.", "",
          "Success rate (95% Wilson interval):", "",
          "| model | " + " | ".join(nb["subtasks"]) + " | all |", "|---" * (len(nb["subtasks"]) + 2) + "|"]
    for label, m in nb["models"].items():
      cells = [f"{_pct(s['success_rate'])} [{_pct(s['ci95'][0])}, {_pct(s['ci95'][1])}]"
               for s in [m["subtasks"][k] for k in nb["subtasks"]] + [m["all"]]]
      L.append(f"| {label} | " + " | ".join(cells) + " |")
    L.append("")
    if nb["metric_names"]:
      paper = PAPER[t]["numbers"] or {}
      L += ["Median errors (paper Table II vs ours, median [IQR]):", "",
            "| model | " + " | ".join(f"{m} (paper)" + f" | {m} (ours)" for m in nb["metric_names"]) + " |",
            "|---" * (2 * len(nb["metric_names"]) + 1) + "|"]
      for label, m in nb["models"].items():
        base = label.rsplit("_s", 1)[0]
        cells = []
        for k in nb["metric_names"]:
          s = m["metrics"].get(k, {})
          cells.append(_num(paper.get(base, {}).get(k)))
          cells.append(f"{_num(s.get('median'))} [{_num((s.get('iqr') or [None])[0])}, "
                       f"{_num((s.get('iqr') or [None, None])[1])}]")
        L.append(f"| {label} | " + " | ".join(cells) + " |")
      L.append("")
    pct = any(c["kind"] == "rate_diff" for c in nb["comparisons"])
    L += ["Paired differences on the same initial positions (" +
          ("Transformer − other, success rate, Newcombe 95% CI" if pct else
           "other − Transformer, median error, paired bootstrap 95% CI") + "):", "",
          "| vs | seed | what | diff [95% CI] | outcome |", "|---|---|---|---|---|"]
    for c in nb["comparisons"]:
      L.append(f"| {c['vs']} | {c['seed']} | {c['what']} | {_ci_str(c, pct)} | {_outcome(c)} |")
    L.append("")
  if att:
    L += ["## Attention (claim d)", "",
          "Per-episode mean of the z-normalised rollout weights (Abnar & Zuidema rollout, paper's W sums), "
          "95% CI over episodes; figures in `attention/<task>_s<seed>/`.", "",
          "| task | seed | mode | contrast | mean [95% CI] | episodes | outcome |", "|---|---|---|---|---|---|---|"]
    for c in att:
      L.append(f"| {c['task']} | {c['seed']} | {c['mode']} | {c['what']} | {_ci_str(c, False)} | {c['n']} | "
               f"{_outcome(c)} |")
    L.append("")
  missing = [t for t in ("pick", "box_push", "change_hands", "knot_tying") if t not in numbers]
  if missing:
    L += ["## Not run", "", "Tasks not in this run: " + ", ".join(missing) + ". KnotTying is not wired into this "
          "pipeline (its per-subtask datasets/models and the programmed release need their own stages).", ""]
  L += ["## Stages", "", "| stage | status | seconds |", "|---|---|---|"]
  L += [f"| {s['stage']} | {s['status']} | {s.get('seconds', 0):.1f} |" for s in stage_log]
  data = {"scale": scale.name, "tasks": list(task_names), "paper": PAPER, "numbers": numbers,
          "training": train_info, "attention": att, "claims": claims}
  return "\n".join(L) + "\n", data


# ---------------------------------------------------------------------------------- pipeline

def stages(scale: Scale, out: str, task_names, progress: bool):
  """(name, done-path, fn) in order; a stage is skipped when its done-path exists."""
  for t in task_names:
    p = Paths(out, t)
    yield f"{t}/demos", p.data, (lambda p=p: stage_demos(scale, p, progress))
    for m, s, label in labels_for(t):
      yield f"{t}/train/{label}", p.train_done(m, s), (lambda p=p, m=m, s=s: stage_train(scale, p, m, s, progress))
    yield f"{t}/evaluate", os.path.join(p.eval, "results.json"), (lambda p=p: stage_evaluate(scale, p, progress))
    for s in SEEDS:
      yield (f"{t}/attention/transformer_s{s}", os.path.join(p.attention(s), "attention.json"),
             (lambda p=p, s=s: stage_attention(scale, p, s, progress)))


def run(scale_name: str, out: str, task_names=None, *, progress: bool = True, results_path: str | None = None,
        log=print) -> dict:
  if scale_name not in SCALES:
    raise ReproduceError(f"unknown --scale {scale_name!r}; valid: {', '.join(SCALES)}")
  scale = SCALES[scale_name]
  from dail_jax import tasks
  task_names = tuple(task_names or scale.tasks)
  for t in task_names:
    if t not in tasks.task_names():
      raise ReproduceError(f"task {t!r} is not available; valid: {', '.join(tasks.task_names())}")
  results_path = results_path or os.path.join(out, "RESULTS.md")
  stage_log = []
  for name, done, fn in stages(scale, out, task_names, progress):
    if os.path.exists(done):
      stage_log.append({"stage": name, "status": "skipped (outputs exist)"})
      log(f"[skip] {name}: {done} exists")
      continue
    log(f"[run]  {name}")
    t0 = time.perf_counter()
    info = fn()
    stage_log.append({"stage": name, "status": "ran", "seconds": time.perf_counter() - t0, "info": info})
  json_path = os.path.splitext(results_path)[0] + ".json"
  if os.path.exists(results_path) and os.path.exists(json_path) and all(s["status"] != "ran" for s in stage_log):
    stage_log.append({"stage": "report", "status": "skipped (outputs exist)"})
    log(f"[skip] report: {results_path} exists")
    return {"stages": stage_log, "results": results_path, "json": json_path}
  t0 = time.perf_counter()
  stage_log.append({"stage": "report", "status": "ran", "seconds": 0.0})
  md, data = build_report(scale, out, task_names, stage_log, os.path.basename(json_path))
  data["stages"] = stage_log
  _json(json_path, data)
  _atomic_write(results_path, md)
  stage_log[-1]["seconds"] = time.perf_counter() - t0
  log(f"[done] {results_path}")
  return {"stages": stage_log, "results": results_path, "json": json_path}


def main(argv=None) -> int:
  import argparse
  import sys
  p = argparse.ArgumentParser(
      prog="python -m experiments.reproduce",
      description="The paper's experiments stage by stage (demos -> train x seeds -> evaluate on the same "
                  "initial positions -> attention -> RESULTS.md). Stages whose outputs exist are skipped.",
      epilog="example: python -m experiments.reproduce --scale smoke   (CPU, minutes; out/reproduce_smoke/)\n"
             "         python -m experiments.reproduce --scale full --out runs/reproduce   (GPU; docs/RESULTS.md)")
  p.add_argument("--scale", default="smoke", choices=tuple(SCALES))
  p.add_argument("--tasks", default=None, help="comma list (default: smoke pick; full pick,box_push,change_hands)")
  p.add_argument("--out", default=None, help="work directory for data/runs/eval/attention "
                 "(default: out/reproduce_smoke or out/reproduce_full)")
  p.add_argument("--results", default=None,
                 help="RESULTS markdown path (default: smoke OUT/RESULTS.md; full docs/RESULTS.md)")
  p.add_argument("--no-progress", action="store_true")
  a = p.parse_args(sys.argv[1:] if argv is None else argv)
  out = a.out or os.path.join("out", f"reproduce_{a.scale}")
  results = a.results or (os.path.join("docs", "RESULTS.md") if a.scale == "full" else None)
  task_names = [t for t in (a.tasks or "").split(",") if t] or None
  from dail_jax.evaluation.core import EvalError
  try:
    r = run(a.scale, out, task_names, progress=not a.no_progress, results_path=results)
  except (ReproduceError, EvalError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"results: {r['results']} ({r['json']})")
  return 0
