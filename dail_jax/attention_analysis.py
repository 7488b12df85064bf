"""Per-step attention of a trained Transformer policy, aggregated like the paper's Figs. 6-8.

Two ways to collect ``(episode, step)`` attention with a subtask label per step:

* ``collect_closed_loop``: the policy drives the simulation (the evaluator's env, detectors,
  renderer and ``make_infer`` pieces, reused through a subclass whose scan also records the
  head-averaged attention and ``task.current_subtask`` at every step).
* ``collect_offline``: the policy is fed the recorded frames/arm states of the dataset's
  validation episodes (no simulation; labels are the stored per-step ``subtask``).

Both return ``Collected``: per episode the (T,) series of W^Image/Gaze/Left/Right from
``attention.rollout`` + ``domain_weights`` (raw, before z-normalisation) and the (T,) labels.
``analyse`` z-normalises each episode over its own steps, aggregates by subtask and resamples
to 100 points; ``write_figures`` draws the bars and the left-vs-right time series (Agg PNGs).

Why average the heads in the scan: rollout averages heads first, so doing it on the device is
exact and keeps the recorded arrays (T, B, layers, 23, 23) 8x smaller.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from dail_jax import attention as att
from dail_jax.evaluation.core import EvalError, Evaluator, Starts, num_worlds, switch_values, take

DOMAINS = tuple(att.DOMAINS)
# The paper's comparisons (claim d): which domain should dominate in which subtask.
EXPECTED = {
    "pick": [("apple", "left", "right"), ("orange", "right", "left")],
    "box_push": [("push", "image", None)],  # image attention higher while pushing than while setting
}


@dataclasses.dataclass
class Collected:
  task: str
  mode: str  # closed_loop | offline
  subtask_names: tuple
  weights: list  # per episode: dict domain -> (T,) raw rollout column sums
  labels: list  # per episode: (T,) int subtask label (-1 = none)
  sources: list  # per episode: where it started (random:seed / dataset:id)


def _domain_series(attn_steps):
  """(T, layers, 23, 23) head-averaged -> dict domain -> (T,) raw weights."""
  a = np.asarray(attn_steps, np.float64)[:, :, None]  # (T, L, 1 head, 23, 23)
  maps = att.rollout(np.moveaxis(a, 1, 0))
  return {k: np.asarray(v, np.float64) for k, v in att.domain_weights(maps).items()}


def _valid_length(labels):
  """Steps up to and including the last labelled one (the episode after all subtasks is cut)."""
  idx = np.nonzero(np.asarray(labels) >= 0)[0]
  return int(idx[-1] + 1) if idx.size else 0


# ----------------------------------------------------------------------------- closed loop

class AttentionEvaluator(Evaluator):
  """The evaluator's scan, model source only, recording attention + labels at every step."""

  def __init__(self, task, model_config, *, steps=None, devices=None):
    if model_config.model.name != "transformer":
      raise EvalError(f"attention analysis needs a 'transformer' checkpoint, got {model_config.model.name!r}")
    super().__init__(task, "model", model_config=model_config, steps=steps, devices=devices)

  def _program(self, params, norm, carry, keys, switches, which):
    """Evaluator._program's step pieces, with the Transformer's attention and the subtask label
    recorded at every step instead of video."""

    def body(carry, _):
      s, ts, oc = carry
      ts, _, rgb, arm = self._sense(s, ts)
      label = jax.vmap(self.task.current_subtask)(ts)
      out = self.infer(params, rgb, arm[:, :10], arm[:, 10:], norm, return_attention=True)
      action = out["action"].astype(jnp.float32)
      close = (out["gripper_logit"] > 0.0).astype(jnp.float32)
      attn = jnp.swapaxes(out["attention"].astype(jnp.float32).mean(axis=2), 0, 1)  # (B, L, 23, 23)
      alive = ~s.failed
      oc, ctrl = self._control(switches, s, ts, oc, action, close)
      s, ts = self._settle(s, ts, self._substeps(s.data, ctrl))
      return (s, ts, oc), {"attn": attn, "label": jnp.where(alive, label, -1)}

    last, rec = jax.lax.scan(body, carry, None, length=self.steps)
    return self._for_finish(last), rec


def collect_closed_loop(task, ckpt: dict, starts: Starts, sources, *, steps=None, chunk=None,
                        progress=True) -> Collected:
  from tqdm import tqdm
  ev = AttentionEvaluator(task, ckpt["config"], steps=steps)
  n = num_worlds(starts)
  c = ev.choose_chunk(ckpt["params"], ckpt["norm"], starts, n, chunk)
  compiled = ev.compile(ckpt["params"], ckpt["norm"], starts, c)
  put = lambda x: jax.device_put(x, ev.replicated)
  params, norm = put(ckpt["params"]), put(ckpt["norm"])
  sw = put(switch_values(ev.switch_defaults, None))
  which = put(np.asarray(0, np.int32))
  weights, labels = [], []
  for i in tqdm(range(int(math.ceil(n / c))), desc="attention", unit="chunk", disable=not progress):
    idx = np.arange(i * c, (i + 1) * c)
    valid = int(min(c, n - i * c))
    idx = np.where(idx < n, idx, idx[0])
    _, rec = compiled(params, norm, take(starts, idx), sw, which)
    attn = np.asarray(rec["attn"])  # (T, B, L, 23, 23)
    lab = np.asarray(rec["label"])  # (T, B)
    for b in range(valid):
      weights.append(_domain_series(attn[:, b]))
      labels.append(lab[:, b].astype(np.int64))
  return Collected(task.name, "closed_loop", tuple(task.subtask_names), weights, labels, list(sources))


# ---------------------------------------------------------------------------------- offline

def collect_offline(task_name: str, ckpt: dict, dataset_path: str, num_episodes: int, *, batch: int = 64,
                    progress=True) -> Collected:
  """The policy on the recorded inputs of the validation episodes (the training run's split)."""
  from tqdm import tqdm
  from dail_jax.evaluation import inputs
  from dail_jax.models.pipeline import make_infer
  cfg = ckpt["config"]
  if cfg.model.name != "transformer":
    raise EvalError(f"attention analysis needs a 'transformer' checkpoint, got {cfg.model.name!r}")
  ds, val = inputs.validation_episodes(dataset_path, task_name, int(cfg.dataset.split_seed),
                                       float(cfg.dataset.val_fraction))
  size = int(cfg.dataset.image_size)
  if tuple(ds.meta.image_size[:2]) != (size, size):
    raise EvalError(f"dataset {dataset_path} has {tuple(ds.meta.image_size)} images, the checkpoint "
                    f"expects {size}x{size}; use the dataset it was trained on")
  infer = make_infer(cfg)
  fn = jax.jit(lambda p, im, l, r, nm: jnp.swapaxes(
      infer(p, im, l, r, nm, return_attention=True)["attention"].astype(jnp.float32).mean(axis=2), 0, 1))
  ids = list(np.asarray(val)[: int(num_episodes)])
  weights, labels, sources = [], [], []
  for i in tqdm(ids, desc="attention (offline)", unit="episode", disable=not progress):
    low = ds.lowdim(int(i))
    imgs = ds.images(int(i))
    state = np.asarray(low["state"], np.float32)
    T = state.shape[0]
    out = []
    for s0 in range(0, T, batch):  # fixed batch shape: one compile for all episodes
      sl = np.arange(s0, s0 + batch)
      sl = np.where(sl < T, sl, T - 1)
      out.append(np.asarray(fn(ckpt["params"], imgs[sl], state[sl, 2:12], state[sl, 12:22], ckpt["norm"])))
    attn = np.concatenate(out, 0)[:T]
    weights.append(_domain_series(attn))
    labels.append(np.asarray(low["subtask"], np.int64))
    sources.append(f"dataset:{int(i)}")
  names = tuple(ds.meta.subtask_names)
  ds.close()
  return Collected(task_name, "offline", names, weights, labels, sources)


# --------------------------------------------------------------------------------- analysis

def _ci(vals):
  vals = np.asarray([x for x in vals if np.isfinite(x)], np.float64)
  n = int(vals.size)
  if n == 0:
    return {"mean": float("nan"), "ci95": [float("nan")] * 2, "n": 0}
  m = float(vals.mean())
  h = 1.959963984540054 * float(vals.std(ddof=1)) / math.sqrt(n) if n > 1 else float("nan")
  return {"mean": m, "ci95": [m - h, m + h], "n": n}


def analyse(col: Collected, length: int = 100) -> dict:
  """Everything attention.json holds: per-subtask means, time series, the claim-(d) contrasts."""
  series, labels = [], []
  for w, lab in zip(col.weights, col.labels):
    T = _valid_length(lab)
    if T < 2:
      continue  # nothing labelled to normalise over
    series.append({k: att.znormalise(np.asarray(v)[:T]) for k, v in w.items()})
    labels.append(np.asarray(lab)[:T])
  by_sub = att.aggregate_by_subtask(series, labels, col.subtask_names)
  ts = {}
  for d in DOMAINS:
    if series:
      r = np.stack([att.resample(s[d], length) for s in series])
      sem = r.std(0, ddof=1) / np.sqrt(len(r)) if len(r) > 1 else np.full(length, np.nan)
      ts[d] = {"mean": r.mean(0).tolist(), "sem": sem.tolist()}
  # Per-episode contrasts (episode = the unit of replication for the CI).
  contrasts = []
  for sub, hi, lo in EXPECTED.get(col.task, []):
    if sub not in col.subtask_names:
      continue
    k = col.subtask_names.index(sub)
    per_ep = []
    for s, lab in zip(series, labels):
      m = lab == k
      if lo is None:  # same domain, this subtask vs the other subtasks
        o = (lab >= 0) & ~m
        if m.any() and o.any():
          per_ep.append(float(s[hi][m].mean() - s[hi][o].mean()))
      elif m.any():
        per_ep.append(float(s[hi][m].mean() - s[lo][m].mean()))
    name = f"{sub}: {hi} - {lo}" if lo else f"{hi}: {sub} - other subtasks"
    contrasts.append({"name": name, "subtask": sub, "higher": hi, "lower": lo, **_ci(per_ep)})
  return {"task": col.task, "mode": col.mode, "num_episodes": len(col.weights),
          "num_episodes_used": len(series), "subtask_names": list(col.subtask_names),
          "by_subtask": by_sub, "time_series": {"length": length, **ts}, "contrasts": contrasts,
          "sources": col.sources}


def verdict(contrast: dict) -> str:
  """'reproduced' when the 95% CI is above 0, 'not reproduced' when it is below or includes 0
  with the wrong sign, 'mixed' when it includes 0 with the expected sign (or is not defined)."""
  lo, hi = contrast["ci95"]
  m = contrast["mean"]
  if not np.isfinite(m) or not (np.isfinite(lo) and np.isfinite(hi)):
    return "mixed"
  if lo > 0:
    return "reproduced"
  if hi < 0 or m <= 0:
    return "not reproduced"
  return "mixed"


# ---------------------------------------------------------------------------------- figures

def _save(plt, fig, ax, title: str, path: str) -> str:
  """The finish both figures share: z-score axis label, title, legend, tight PNG."""
  ax.set_ylabel("normalised attention (z)")
  ax.set_title(title)
  ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)
  return os.path.basename(path)


def write_figures(result: dict, out_dir: str) -> list[str]:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  subs = result["subtask_names"]
  fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(subs), 3.2))
  w = 0.8 / len(DOMAINS)
  for j, d in enumerate(DOMAINS):
    m = [result["by_subtask"][s][d]["mean"] for s in subs]
    e = [result["by_subtask"][s][d]["sem"] for s in subs]
    e = [0.0 if not np.isfinite(x) else x for x in e]
    ax.bar(np.arange(len(subs)) + (j - 1.5) * w, m, w, yerr=e, label=d, capsize=2)
  ax.set_xticks(np.arange(len(subs)), subs)
  ax.axhline(0, color="k", lw=0.5)
  names = [_save(plt, fig, ax, f"{result['task']}: attention per input domain ({result['mode']}, "
                 f"n={result['num_episodes_used']})", os.path.join(out_dir, "attention_by_subtask.png"))]
  ts = result["time_series"]
  fig, ax = plt.subplots(figsize=(5, 3))
  x = np.linspace(0, 100, ts["length"])
  for d in ("left", "right", "image"):
    if d not in ts:
      continue
    m, s = np.asarray(ts[d]["mean"]), np.nan_to_num(np.asarray(ts[d]["sem"]))
    ax.plot(x, m, label=d)
    ax.fill_between(x, m - s, m + s, alpha=0.25)
  ax.set_xlabel("episode progress (%)")
  names.append(_save(plt, fig, ax, f"{result['task']}: attention over the episode",
                     os.path.join(out_dir, "attention_time_series.png")))
  return names


ATTENTION_JSON = "attention.json"


def check_out(out_dir: str, force: bool = False) -> str:
  """Refuse (one line) an --out that is not a previous attention analysis (attention.json)."""
  from dail_jax import io
  return io.check_output(out_dir, own=io.has_files(ATTENTION_JSON), force=force, tool="experiments.attention")


def write_outputs(result: dict, out_dir: str, *, force: bool = False) -> list[str]:
  """attention.json + PNGs, atomically (dail_jax.io.AtomicDir, renamed over ``out_dir``), which
  may be new, empty or a previous analysis; anything else only with ``force``."""
  from dail_jax import io
  from dail_jax.evaluation.report import json_clean
  check_out(out_dir, force)
  with io.AtomicDir(out_dir) as tmp:
    with open(tmp.path(ATTENTION_JSON), "w") as f:
      json.dump(json_clean(result), f, indent=1)
    return [ATTENTION_JSON] + write_figures(result, tmp.tmp)


# -------------------------------------------------------------------------------------- CLI

def build_parser():
  import argparse
  p = argparse.ArgumentParser(
      prog="python -m experiments.attention",
      description="Attention rollout of a Transformer policy per step, aggregated by subtask "
                  "(attention.json + PNG figures like the paper's).",
      epilog="example: python -m experiments.attention --checkpoint runs/pick/transformer --task pick "
             "--num-episodes 256 --out results/pick_attention")
  p.add_argument("--checkpoint", required=True, help="training run directory of a transformer model")
  p.add_argument("--task", required=True, help="pick | box_push | change_hands | knot_tying")
  p.add_argument("--num-episodes", type=int, default=256, help="episodes to run or read (default 256)")
  p.add_argument("--out", required=True, help="output directory (written atomically; replaces only a previous "
                 "analysis, i.e. one holding attention.json, unless --force)")
  p.add_argument("--force", action="store_true", help="replace --out even if it is not a previous analysis")
  p.add_argument("--offline", action="store_true",
                 help="feed the dataset's validation episodes instead of running closed loop")
  p.add_argument("--initial-positions", default="dataset", choices=("dataset", "random"),
                 help="closed loop: validation episodes of the checkpoint's dataset, or sampler draws")
  p.add_argument("--dataset", default=None, help="HDF5 dataset (default: the checkpoint's dataset.path)")
  p.add_argument("--seed", type=int, default=0, help="seed for --initial-positions random")
  p.add_argument("--steps", type=int, default=None, help="closed-loop control steps (default: the task's)")
  p.add_argument("--chunk-size", type=int, default=None, help="worlds per compiled call")
  p.add_argument("--which", default="best", choices=("best", "latest"), help="checkpoint to restore")
  p.add_argument("--no-progress", action="store_true", help="no progress bar (logs, CI)")
  return p


def run_cli(argv) -> dict:
  args = build_parser().parse_args(argv)
  from dail_jax import tasks
  from dail_jax.evaluation import inputs
  from dail_jax.evaluation.run import check_args, cli_starts
  check_args(args, check_out)
  ckpt = inputs.load_checkpoint(args.checkpoint, args.task, "transformer", args.which)
  cfg = ckpt["config"]
  path = args.dataset or ckpt["dataset"]["path"]
  progress = not args.no_progress
  if args.offline:
    if not path:
      raise EvalError("the checkpoint was trained on synthetic data, so it has no dataset; pass --dataset PATH "
                      "or run closed loop with --initial-positions random")
    col = collect_offline(args.task, ckpt, path, args.num_episodes, progress=progress)
  else:
    task = tasks.get_task(args.task)
    starts, _, sources, _ = cli_starts(task, args.initial_positions, int(args.num_episodes), args.seed, path,
                                       int(cfg.dataset.split_seed), float(cfg.dataset.val_fraction),
                                       "the checkpoint was trained on synthetic data")
    col = collect_closed_loop(task, ckpt, starts, sources, steps=args.steps, chunk=args.chunk_size,
                              progress=progress)
  result = analyse(col)
  result["checkpoint"] = ckpt["path"]
  result["checkpoint_step"] = ckpt["step"]
  write_outputs(result, args.out, force=args.force)
  return result


def summary_line(result: dict) -> str:
  parts = [f"{c['name']} = {c['mean']:+.3f} [{c['ci95'][0]:+.3f}, {c['ci95'][1]:+.3f}] (n={c['n']})"
           for c in result["contrasts"]]
  return (f"{result['task']} ({result['mode']}): {result['num_episodes_used']}/{result['num_episodes']} episodes; "
          + ("; ".join(parts) if parts else "no paper contrast for this task"))


def main(argv=None) -> int:
  from dail_jax.evaluation.run import guarded_main
  return guarded_main(run_cli, lambda result: [summary_line(result)], argv)
