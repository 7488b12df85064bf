"""Per-step attention of a trained Transformer policy, aggregated like the paper's Figs. 6-8.

Two ways to collect ``(episode, step)`` attention with a subtask label per step:

* ``collect_closed_loop``: the policy drives the simulation (the evaluator's env, detectors,
  renderer and ``make_infer`` pieces, reused through a subclass whose scan also records the
  head-averaged attention and ``task.current_subtask`` at every step).
* ``collect_offline``: the policy is fed the recorded frames/arm states of the dataset's
  validation episodes (no simulation; labels are the stored per-step ``subtask``).

Both return ``Collected``: per episode the (T,) series of W^Image/Gaze/Left/Right from
``attention.rollout`` + ``domain_weights`` (raw, before z-normalisation) and the (T,) labels,
for the trained policy and for the random-initialised null (``null_params``: the same config
with the policy freshly initialised, fed the very inputs the trained policy saw).
``analyse`` z-normalises each episode over its own steps, aggregates by subtask, resamples
to 100 points and tests the paper's statements (``CONTRASTS``) against two nulls; ``write_figures``
draws the bars and the left-vs-right time series (Agg PNGs).

The paper's statements and what is counted (Sec. V-D): Pick, "when using the left arm
(apple-picking), the Transformer pays more attention to the states of the left arm, and vice
versa"; BoxPush, "in the Set subtask, the Transformer attended more to the left arm and right arm
states than the image embedding. In contrast, in the Push subtask, it attended to the image
embedding". Each task's statement has two parts, one per subtask, and after z-normalising each
domain over the episode they are one statistic: every z-series has mean 0 over the labelled
steps, so with two subtasks ``n_1 m_1(d) + n_2 m_2(d) = 0`` for every domain d and part 2 is part 1
times ``n_1 / n_2`` in every episode. So each task has ONE counted contrast, the mean of its parts'
episode means; the parts are reported beside it, not counted.

A contrast is reproduced only if its 95% CI over episodes lies above 0 and above the 95% CI of
both nulls: ``random_init`` (the same statistic from the random-initialised Transformer on the
same inputs and labels: attention that follows the inputs without any learning) and
``shuffled_boundaries`` (the trained model's attention with each episode's subtask boundaries
redrawn uniformly at random, the subtasks kept in their order: attention that drifts over the
episode without following the subtasks).

Why average the heads in the scan: rollout averages heads first, so doing it on the device is
exact and keeps the recorded arrays (T, B, layers, 23, 23) 8x smaller.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from dail_jax.analysis import rollout as att
from dail_jax import io
from dail_jax.evaluation import inputs
from dail_jax.evaluation.report import json_clean
from dail_jax.evaluation.run import check_args, cli_starts, eval_task, guarded_main
from dail_jax.training.config import take_overrides
from dail_jax.evaluation.core import EvalError, Evaluator, Starts, num_worlds, switch_values, take
from dail_jax.models import get_model
from dail_jax.models.pipeline import make_infer
import argparse

DOMAINS = tuple(att.DOMAINS)
# The paper's statements (claim d, module docstring): one counted contrast per task, made of one
# part per subtask, each part a signed sum of z-normalised domains averaged over that subtask's steps.
CONTRASTS = {
    "pick": [
        {
            "name": "working arm - idle arm",
            "parts": (
                ("apple", {"left": 1.0, "right": -1.0}, "apple: left - right"),
                ("orange", {"right": 1.0, "left": -1.0}, "orange: right - left"),
            ),
        }
    ],
    "box_push": [
        {
            "name": "set: arms - image, push: image - arms",
            "parts": (
                ("set", {"left": 0.5, "right": 0.5, "image": -1.0}, "set: arms - image"),
                ("push", {"image": 1.0, "left": -0.5, "right": -0.5}, "push: image - arms"),
            ),
        }
    ],
}
NULL_SEED = 7919  # init key of the random-initialised null policy (not a training seed)
SHUFFLE_DRAWS = 32  # random boundary draws per episode, averaged, for the shuffled-boundaries null
SHUFFLE_SEED = 0
NULLS = ("random_init", "shuffled_boundaries")


@dataclasses.dataclass
class Collected:
    task: str
    mode: str  # closed_loop | offline
    subtask_names: tuple
    weights: list  # per episode: dict domain -> (T,) raw rollout column sums
    labels: list  # per episode: (T,) int subtask label (-1 = none)
    sources: list  # per episode: where it started (random:seed / dataset:id)
    # per episode: the random-initialised null's weights on the same inputs (None: not computed)
    null_weights: list | None = None
    null_seed: int | None = None


def _domain_series(attn_steps):
    """(T, layers, 23, 23) head-averaged -> dict domain -> (T,) raw weights."""
    a = np.asarray(attn_steps, np.float64)[:, :, None]  # (T, L, 1 head, 23, 23)
    maps = att.rollout(np.moveaxis(a, 1, 0))
    return {k: np.asarray(v, np.float64) for k, v in att.domain_weights(maps).items()}


def _valid_length(labels):
    """Steps up to and including the last labelled one (the episode after all subtasks is cut)."""
    idx = np.nonzero(np.asarray(labels) >= 0)[0]
    return int(idx[-1] + 1) if idx.size else 0


def null_params(ckpt: dict, seed: int = NULL_SEED) -> dict:
    """The checkpoint's params with the policy freshly initialised (same config, init key ``seed``).
    The trained gaze MDN is kept, so the null crops where the trained policy crops and only the
    Transformer is untrained."""
    cfg = ckpt["config"]
    return {
        **ckpt["params"],
        "policy": get_model(cfg.model.name, cfg).init(jax.random.PRNGKey(int(seed))),
    }


def _head_mean(attention):
    """(L, B, heads, 23, 23) -> (B, L, 23, 23) float32."""
    return jnp.swapaxes(attention.astype(jnp.float32).mean(axis=2), 0, 1)


# ----------------------------------------------------------------------------- closed loop


class AttentionEvaluator(Evaluator):
    """The evaluator's scan, model source only, recording attention + labels at every step.
    ``params`` is ``{"trained": checkpoint params, "null": null_params(...)}``: the trained policy
    acts, the null sees the same images, crop (the trained gaze) and arm states."""

    def __init__(self, task, model_config, *, steps=None, devices=None):
        if model_config.model.name != "transformer":
            raise EvalError(
                f"attention analysis needs a 'transformer' checkpoint, got {model_config.model.name!r}"
            )
        super().__init__(task, "model", model_config=model_config, steps=steps, devices=devices)

    def _program(self, params, norm, carry, keys, switches, which):
        """Evaluator._program's step pieces, with the Transformer's attention and the subtask label
        recorded at every step instead of video."""

        def body(carry, _):
            s, ts, oc = carry
            ts, _, rgb, arm = self._sense(s, ts)
            label = jax.vmap(self.task.current_subtask)(ts)
            out = self.infer(
                params["trained"], rgb, arm[:, :10], arm[:, 10:], norm, return_attention=True
            )
            null = self.infer(
                params["null"],
                rgb,
                arm[:, :10],
                arm[:, 10:],
                norm,
                return_attention=True,
                gaze=out["gaze"],
            )  # (its unused MDN is dead code to XLA)
            action = out["action"].astype(jnp.float32)
            close = (out["gripper_logit"] > 0.0).astype(jnp.float32)
            alive = ~s.failed
            s, ts, oc = self._advance(switches, s, ts, oc, action, close)
            return (s, ts, oc), {
                "attn": _head_mean(out["attention"]),
                "null_attn": _head_mean(null["attention"]),
                "label": jnp.where(alive, label, -1),
            }

        last, rec = jax.lax.scan(body, carry, None, length=self.steps)
        return self._for_finish(last), rec


def collect_closed_loop(
    task,
    ckpt: dict,
    starts: Starts,
    sources,
    *,
    steps=None,
    chunk=None,
    progress=True,
    null_seed: int = NULL_SEED,
) -> Collected:
    ev = AttentionEvaluator(task, ckpt["config"], steps=steps)
    n = num_worlds(starts)
    both = {"trained": ckpt["params"], "null": null_params(ckpt, null_seed)}
    c = ev.choose_chunk(both, ckpt["norm"], starts, n, chunk)
    compiled = ev.compile(both, ckpt["norm"], starts, c)
    put = lambda x: jax.device_put(x, ev.replicated)
    params, norm = put(both), put(ckpt["norm"])
    sw = put(switch_values(ev.switch_defaults, None))
    which = put(np.asarray(0, np.int32))
    weights, nulls, labels = [], [], []
    for i in tqdm(
        range(int(math.ceil(n / c))), desc="attention", unit="chunk", disable=not progress
    ):
        idx = np.arange(i * c, (i + 1) * c)
        valid = int(min(c, n - i * c))
        idx = np.where(idx < n, idx, idx[0])
        _, rec = compiled(params, norm, take(starts, idx), sw, which)
        attn, null = np.asarray(rec["attn"]), np.asarray(rec["null_attn"])  # (T, B, L, 23, 23)
        lab = np.asarray(rec["label"])  # (T, B)
        for b in range(valid):
            weights.append(_domain_series(attn[:, b]))
            nulls.append(_domain_series(null[:, b]))
            labels.append(lab[:, b].astype(np.int64))
    return Collected(
        task.name,
        "closed_loop",
        tuple(task.subtask_names),
        weights,
        labels,
        list(sources),
        nulls,
        int(null_seed),
    )


# ---------------------------------------------------------------------------------- offline


def collect_offline(
    task_name: str,
    ckpt: dict,
    dataset_path: str,
    num_episodes: int,
    *,
    batch: int = 64,
    progress=True,
    null_seed: int = NULL_SEED,
) -> Collected:
    """The policy (and the random-initialised null) on the recorded inputs of the validation
    episodes (the training run's split)."""
    cfg = ckpt["config"]
    if cfg.model.name != "transformer":
        raise EvalError(
            f"attention analysis needs a 'transformer' checkpoint, got {cfg.model.name!r}"
        )
    ds, val = inputs.validation_episodes(
        dataset_path, task_name, int(cfg.dataset.split_seed), float(cfg.dataset.val_fraction)
    )
    size = int(cfg.dataset.image_size)
    if tuple(ds.meta.image_size[:2]) != (size, size):
        raise EvalError(
            f"dataset {dataset_path} has {tuple(ds.meta.image_size)} images, the checkpoint "
            f"expects {size}x{size}; use the dataset it was trained on"
        )
    infer = make_infer(cfg)

    def both(p, pn, im, l, r, nm):
        out = infer(p, im, l, r, nm, return_attention=True)
        null = infer(pn, im, l, r, nm, return_attention=True, gaze=out["gaze"])
        return _head_mean(out["attention"]), _head_mean(null["attention"])

    fn = jax.jit(both)
    pnull = null_params(ckpt, null_seed)
    ids = list(np.asarray(val)[: int(num_episodes)])
    weights, nulls, labels, sources = [], [], [], []
    for i in tqdm(ids, desc="attention (offline)", unit="episode", disable=not progress):
        low = ds.lowdim(int(i))
        imgs = ds.images(int(i))
        state = np.asarray(low["state"], np.float32)
        T = state.shape[0]
        out, out_null = [], []
        for s0 in range(0, T, batch):  # fixed batch shape: one compile for all episodes
            sl = np.arange(s0, s0 + batch)
            sl = np.where(sl < T, sl, T - 1)
            a, an = fn(
                ckpt["params"], pnull, imgs[sl], state[sl, 2:12], state[sl, 12:22], ckpt["norm"]
            )
            out.append(np.asarray(a))
            out_null.append(np.asarray(an))
        weights.append(_domain_series(np.concatenate(out, 0)[:T]))
        nulls.append(_domain_series(np.concatenate(out_null, 0)[:T]))
        labels.append(np.asarray(low["subtask"], np.int64))
        sources.append(f"dataset:{int(i)}")
    names = tuple(ds.meta.subtask_names)
    ds.close()
    return Collected(task_name, "offline", names, weights, labels, sources, nulls, int(null_seed))


# --------------------------------------------------------------------------------- analysis


def _ci(vals):
    vals = np.asarray([x for x in vals if np.isfinite(x)], np.float64)
    n = int(vals.size)
    if n == 0:
        return {"mean": float("nan"), "ci95": [float("nan")] * 2, "n": 0}
    m = float(vals.mean())
    h = 1.959963984540054 * float(vals.std(ddof=1)) / math.sqrt(n) if n > 1 else float("nan")
    return {"mean": m, "ci95": [m - h, m + h], "n": n}


def _normalised(weights, labels):
    """Per episode: (z-normalised series over its labelled steps, labels), or None if < 2 steps."""
    T = _valid_length(labels)
    if T < 2:
        return None  # nothing labelled to normalise over
    return {k: att.znormalise(np.asarray(v)[:T]) for k, v in weights.items()}, np.asarray(labels)[
        :T
    ]


def _part_means(series: dict, lab, spec: dict, names) -> list:
    """Per part of ``spec``: the mean over its subtask's steps of the signed domain sum (NaN when
    the subtask has no step)."""
    out = []
    for sub, w, _ in spec["parts"]:
        m = lab == names.index(sub)
        out.append(
            float(sum(c * series[d][m] for d, c in w.items()).mean()) if m.any() else float("nan")
        )
    return out


def _counts(lab, spec: dict, names) -> bool:
    """A contrast is defined for an episode with steps of at least two of its subtasks: with one,
    the z-normalised statistic is 0 by construction and says nothing."""
    return sum(int(np.any(lab == names.index(sub))) for sub, _, _ in spec["parts"]) >= 2


def shuffle_boundaries(lab, rng: np.random.Generator):
    """The labels with their boundaries redrawn: the same runs of labels in the same order, cut at
    positions drawn uniformly without replacement (each run keeps at least one step)."""
    lab = np.asarray(lab)
    starts = np.concatenate([[0], np.nonzero(np.diff(lab))[0] + 1])
    runs = lab[starts]
    cuts = np.sort(rng.choice(np.arange(1, lab.size), size=runs.size - 1, replace=False))
    return np.repeat(runs, np.diff(np.concatenate([[0], cuts, [lab.size]])))


def _contrast_value(series, lab, spec, names) -> float:
    return float(np.mean(_part_means(series, lab, spec, names)))


def _shuffled_value(series, lab, spec, names, rng) -> float:
    """Mean over SHUFFLE_DRAWS boundary draws of the contrast on the trained model's attention."""
    return float(
        np.mean(
            [
                _contrast_value(series, shuffle_boundaries(lab, rng), spec, names)
                for _ in range(SHUFFLE_DRAWS)
            ]
        )
    )


def _finite(x) -> bool:
    """A number, not None (JSON's NaN) or NaN."""
    return x is not None and bool(np.isfinite(x))


def null_upper(contrast: dict) -> float | None:
    """The highest upper 95% bound of the nulls (None when a null is missing or undefined)."""
    his = [((contrast.get("null") or {}).get(k) or {}).get("ci95", [None, None])[1] for k in NULLS]
    return float(max(his)) if all(_finite(h) for h in his) else None


def beats_null(contrast: dict) -> bool:
    """The contrast's 95% CI is above 0 and above the 95% CI of every null."""
    lo, nh = contrast["ci95"][0], null_upper(contrast)
    return _finite(lo) and lo > 0 and nh is not None and lo > nh


def analyse(col: Collected, length: int = 100) -> dict:
    """Everything attention.json holds: per-subtask means, time series, the claim-(d) contrasts
    with their parts and nulls."""
    names = col.subtask_names
    kept = []  # (series, labels, null series or None)
    for i, (w, lab) in enumerate(zip(col.weights, col.labels)):
        e = _normalised(w, lab)
        if e is not None:
            nw = _normalised(col.null_weights[i], lab)[0] if col.null_weights is not None else None
            kept.append((e[0], e[1], nw))
    series, labels = [e[0] for e in kept], [e[1] for e in kept]
    by_sub = att.aggregate_by_subtask(series, labels, names)
    ts = {}
    for d in DOMAINS:
        if series:
            r = np.stack([att.resample(s[d], length) for s in series])
            sem = r.std(0, ddof=1) / np.sqrt(len(r)) if len(r) > 1 else np.full(length, np.nan)
            ts[d] = {"mean": r.mean(0).tolist(), "sem": sem.tolist()}
    # Per-episode contrasts (episode = the unit of replication for the CI), each with its nulls.
    contrasts = []
    rng = np.random.default_rng(SHUFFLE_SEED)
    for spec in CONTRASTS.get(col.task, []):
        if any(sub not in names for sub, _, _ in spec["parts"]):
            continue
        eps = [(s, lab, nw) for s, lab, nw in kept if _counts(lab, spec, names)]
        parts = np.asarray(
            [_part_means(s, lab, spec, names) for s, lab, _ in eps], np.float64
        ).reshape(len(eps), len(spec["parts"]))
        values = [_contrast_value(s, lab, spec, names) for s, lab, _ in eps]
        null = {
            "shuffled_boundaries": {
                **_ci([_shuffled_value(s, lab, spec, names, rng) for s, lab, _ in eps]),
                "draws_per_episode": SHUFFLE_DRAWS,
            }
        }
        if col.null_weights is not None:
            null["random_init"] = {
                **_ci([_contrast_value(nw, lab, spec, names) for _, lab, nw in eps]),
                "init_seed": col.null_seed,
            }
        c = {
            "name": spec["name"],
            "counted": True,
            **_ci(values),
            "parts": [
                {"name": pname, "subtask": sub, "weights": dict(w), **_ci(parts[:, j])}
                for j, (sub, w, pname) in enumerate(spec["parts"])
            ],
            "null": null,
        }
        c["null_ci95_hi"] = null_upper(c)
        c["beats_null"] = beats_null(c)
        contrasts.append(c)
    return {
        "task": col.task,
        "mode": col.mode,
        "num_episodes": len(col.weights),
        "num_episodes_used": len(series),
        "subtask_names": list(names),
        "by_subtask": by_sub,
        "time_series": {"length": length, **ts},
        "contrasts": contrasts,
        "nulls": {
            "random_init": "the same config with the policy freshly initialised (init key "
            f"{col.null_seed}; the trained gaze MDN kept), on the same inputs and labels"
            if col.null_weights is not None
            else None,
            "shuffled_boundaries": f"the trained attention with each episode's subtask boundaries "
            f"redrawn uniformly ({SHUFFLE_DRAWS} draws, order kept)",
        },
        "sources": col.sources,
    }


def verdict(contrast: dict) -> str:
    """'reproduced' when the 95% CI is above 0 and above both nulls' CIs; 'not reproduced' when
    the mean is not above 0, the CI is below 0, or the mean is not above a null's CI; 'mixed'
    otherwise (the expected sign beyond the nulls' CIs, but the CIs overlap or are undefined)."""
    hi, m = contrast["ci95"][1], contrast["mean"]
    if not _finite(m):
        return "mixed"
    if beats_null(contrast):
        return "reproduced"
    nh = null_upper(contrast)
    if m <= 0 or (_finite(hi) and hi < 0) or (nh is not None and m <= nh):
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
    names = [
        _save(
            plt,
            fig,
            ax,
            f"{result['task']}: attention per input domain ({result['mode']}, "
            f"n={result['num_episodes_used']})",
            os.path.join(out_dir, "attention_by_subtask.png"),
        )
    ]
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
    names.append(
        _save(
            plt,
            fig,
            ax,
            f"{result['task']}: attention over the episode",
            os.path.join(out_dir, "attention_time_series.png"),
        )
    )
    return names


ATTENTION_JSON = "attention.json"


def check_out(out_dir: str, force: bool = False) -> str:
    """Refuse (one line) an --out that is not a previous attention analysis (attention.json)."""
    return io.check_output(
        out_dir, own=io.has_files(ATTENTION_JSON), force=force, tool="experiments.attention"
    )


def write_outputs(result: dict, out_dir: str, *, force: bool = False) -> list[str]:
    """attention.json + PNGs, atomically (dail_jax.io.AtomicDir, renamed over ``out_dir``), which
    may be new, empty or a previous analysis; anything else only with ``force``."""
    check_out(out_dir, force)
    with io.AtomicDir(out_dir) as tmp:
        with open(tmp.path(ATTENTION_JSON), "w") as f:
            json.dump(json_clean(result), f, indent=1)
        return [ATTENTION_JSON] + write_figures(result, tmp.tmp)


# -------------------------------------------------------------------------------------- CLI


def build_parser():

    p = argparse.ArgumentParser(
        prog="python -m experiments.attention",
        description="Attention rollout of a Transformer policy per step, aggregated by subtask "
        "(attention.json + PNG figures like the paper's).",
        epilog="example: python -m experiments.attention --checkpoint runs/pick/transformer --task pick "
        "--num-episodes 256 --out results/pick_attention. --config.task.KEY=VALUE (repeatable) edits "
        "the closed loop's task config (the checkpoint's), as in experiments.evaluate.",
    )
    p.add_argument(
        "--checkpoint", required=True, help="training run directory of a transformer model"
    )
    p.add_argument("--task", required=True, help="pick | box_push | change_hands | knot_tying")
    p.add_argument(
        "--num-episodes", type=int, default=256, help="episodes to run or read (default 256)"
    )
    p.add_argument(
        "--out",
        required=True,
        help="output directory (written atomically; replaces only a previous "
        "analysis, i.e. one holding attention.json, unless --force)",
    )
    p.add_argument(
        "--force", action="store_true", help="replace --out even if it is not a previous analysis"
    )
    p.add_argument(
        "--offline",
        action="store_true",
        help="feed the dataset's validation episodes instead of running closed loop",
    )
    p.add_argument(
        "--initial-positions",
        default="dataset",
        choices=("dataset", "random"),
        help="closed loop: validation episodes of the checkpoint's dataset, or sampler draws",
    )
    p.add_argument(
        "--dataset", default=None, help="HDF5 dataset (default: the checkpoint's dataset.path)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed for --initial-positions random")
    p.add_argument(
        "--steps", type=int, default=None, help="closed-loop control steps (default: the task's)"
    )
    p.add_argument("--chunk-size", type=int, default=None, help="worlds per compiled call")
    p.add_argument(
        "--which", default="best", choices=("best", "latest"), help="checkpoint to restore"
    )
    p.add_argument(
        "--null-seed",
        type=int,
        default=NULL_SEED,
        help=f"init key of the random-initialised null Transformer (default {NULL_SEED})",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar (logs, CI)")
    return p


def run_cli(argv) -> dict:
    argv, overrides = take_overrides(sys.argv[1:] if argv is None else argv, "task")
    args = build_parser().parse_args(argv)
    check_args(args, check_out)
    if overrides and args.offline:
        raise EvalError(
            "--config.task.KEY=VALUE edits the closed loop's task; --offline replays a dataset, "
            "so drop one of them"
        )
    ckpt = inputs.load_checkpoint(args.checkpoint, args.task, "transformer", args.which)
    cfg = ckpt["config"]
    path = args.dataset or ckpt["dataset"]["path"]
    progress = not args.no_progress
    if args.offline:
        if not path:
            raise EvalError(
                "the checkpoint was trained on synthetic data, so it has no dataset; pass --dataset PATH "
                "or run closed loop with --initial-positions random"
            )
        col = collect_offline(
            args.task, ckpt, path, args.num_episodes, progress=progress, null_seed=args.null_seed
        )
    else:
        task = eval_task(args.task, [ckpt], overrides)
        starts, _, sources, _ = cli_starts(
            task,
            args.initial_positions,
            int(args.num_episodes),
            args.seed,
            path,
            int(cfg.dataset.split_seed),
            float(cfg.dataset.val_fraction),
            "the checkpoint was trained on synthetic data",
        )
        col = collect_closed_loop(
            task,
            ckpt,
            starts,
            sources,
            steps=args.steps,
            chunk=args.chunk_size,
            progress=progress,
            null_seed=args.null_seed,
        )
    result = analyse(col)
    result["checkpoint"] = ckpt["path"]
    result["checkpoint_step"] = ckpt["step"]
    write_outputs(result, args.out, force=args.force)
    return result


def summary_line(result: dict) -> str:
    fmt = lambda c: f"{c['mean']:+.3f} [{c['ci95'][0]:+.3f}, {c['ci95'][1]:+.3f}]"
    parts = [
        f"{c['name']} = {fmt(c)} (n={c['n']}; nulls: "
        + ", ".join(f"{k} {fmt(v)}" for k, v in c["null"].items())
        + f") -> {verdict(c)}"
        for c in result["contrasts"]
    ]
    return (
        f"{result['task']} ({result['mode']}): {result['num_episodes_used']}/{result['num_episodes']} episodes; "
        + ("; ".join(parts) if parts else "no paper contrast for this task")
    )


def main(argv=None) -> int:
    return guarded_main(run_cli, lambda result: [summary_line(result)], argv)
