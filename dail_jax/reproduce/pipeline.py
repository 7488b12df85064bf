"""The paper's experiments end to end, stage by stage and resumable (docs/REPRODUCE.md).

    demos -> train (transformer, baseline [+ baseline_gap on Pick]) x seeds (0, 1)
          -> evaluate every model on the SAME initial positions -> attention -> RESULTS.md

KnotTying, as in the paper, is recorded and trained per subtask (pick_up, grasp, pull_out,
release_and_pick): one dataset and one model per subtask, each evaluated from the expert's
pre-rolled start of its subtask, with the paper's programmed release and final tie applied on
top of the learned actions.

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
import time

import numpy as np

# The rest of dail_jax is imported inside the stage functions on purpose: the CLI sets the XLA flags of the
# scale (runtime.setup, FAST_COMPILE_XLA_FLAGS) before anything imports JAX.
from dail_jax import io, runtime
from dail_jax.evaluation import stats
from dail_jax.tasks import KNOT_TYING_SUBTASKS, task_names  # names only: no JAX

ROOT = os.path.dirname(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
)  # the repository
SEEDS = (0, 1)
EVAL_SEED = 1000  # sampler seed of the evaluation initial positions (disjoint from demo seeds 0..)
KNOT_SUBTASKS = KNOT_TYING_SUBTASKS
# KnotTying as one task: one policy trained on full-episode demonstrations (each holds all four
# subtasks, so the file is the union of the four subtask datasets) and evaluated in full episodes
# from the initial layout; reported as its own section, KNOT_ONE (claim c3)
KNOT_FULL = "full"
KNOT_ONE = "knot_tying_one"
# XLA's backend optimisation off (as train.xla_fast_compile): ~2x faster CPU compiles of the MJX
# programs, ~3.5x slower physics; the smoke scale is compile-bound, so it wins there.
FAST_COMPILE_XLA_FLAGS = (
    "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
)

# The paper's numbers. Only BoxPush has numbers in the tex (Table II, medians of 24 trials); the
# success rates of Pick, ChangeHands and KnotTying are bar charts whose values are not in the text.
PAPER = {
    "pick": {
        "trials": 24,
        "numbers": None,
        "text": "Fig. 9 (bar chart, 24 trials): Transformer above baseline and baseline-GAP on apple and orange; "
        "no numbers in the tex",
    },
    "box_push": {
        "trials": 24,
        "numbers": {
            "baseline": {
                "orientation_error_deg": 9.57,
                "top_left_error_mm": 35.7,
                "top_right_error_mm": 36.4,
            },
            "transformer": {
                "orientation_error_deg": 1.99,
                "top_left_error_mm": 21.3,
                "top_right_error_mm": 12.2,
            },
        },
        "text": "Table II (median of 24 trials)",
    },
    "change_hands": {
        "trials": 24,
        "numbers": None,
        "text": "Fig. 11 (bar chart, 24 trials, seeds 0 and 1): Transformer 'achieved a high success rate'; "
        "no numbers in the tex",
    },
    "knot_tying": {
        "trials": 12,
        "numbers": None,
        "text": "Fig. 12 (bar chart, 12 trials): Transformer above baseline; the text gives the Transformer's "
        "failures: 1 at PickUp, 3 at Grasp, 3 at ReleaseAndPick; no rates in the tex",
    },
    KNOT_ONE: {
        "trials": 12,
        "numbers": None,
        "text": "Fig. 12 as above, read as one KnotTying policy run through a whole trial (the paper's MLP of 400 "
        "'because KnotTying requires a more complicated policy')",
    },
}
CLAIMS = {
    "a": (
        "pick",
        "the Transformer has higher Pick subtask success than the baseline and baseline-GAP",
    ),
    "b": (
        "box_push",
        "the Transformer has lower BoxPush orientation and corner errors than the baseline",
    ),
    "c": (
        "change_hands",
        "the Transformer has higher ChangeHands subtask success than the baseline",
    ),
    "c2": ("knot_tying", "the Transformer has higher KnotTying subtask success than the baseline"),
    "c3": (
        KNOT_ONE,
        "one KnotTying policy in full episodes: the Transformer has higher subtask success than "
        "the baseline",
    ),
    "d": (
        None,
        "attention goes to the working arm (Pick: left while picking the apple, right while picking "
        "the orange; one statistic, counted once) and, in BoxPush, to the arms while setting and to the "
        "image while pushing (one statistic), beyond a random-initialised Transformer and shuffled subtask "
        "boundaries",
    ),
}
ALL_TASKS = task_names()
# the nulls of attention.json's contrasts (attention_analysis.NULLS), in the report's column order
ATTENTION_NULLS = ("random_init", "shuffled_boundaries")


class ReproduceError(ValueError):
    """Bad arguments or inconsistent stage outputs; one line."""


@dataclasses.dataclass(frozen=True)
class Scale:
    name: str
    tasks: tuple
    num_demos: dict | None  # task -> count (KnotTying: per subtask); None = the paper's counts
    image_size: int
    demo_batch: int
    config_arg: str  # appended to experiments/configs/<task>.py: ('' = paper config, 'smoke')
    train_overrides: dict
    eval_episodes: int
    eval_steps: int | None
    attention_episodes: int
    attention_offline: bool
    # "shared": one evaluation stage per task with ONE compiled program for all its models (CPU:
    # the MJX physics compile is paid once, not once per architecture); "per_model": one stage per
    # model (both seeds), so each stays inside a 10-minute GPU call.
    eval_groups: str = "shared"
    fast_compile: bool = False  # the CLI sets FAST_COMPILE_XLA_FLAGS before JAX starts
    demo_compression: str = "gzip"  # image chunks of the demo files (see demos.generate)
    seeds: tuple = SEEDS  # training seeds of every model (the paper: 0 and 1)
    models: tuple = ()  # the models trained (a subset of the paper's; () = all of them)
    # overrides of the gaze network's run only (after train_overrides), e.g. a shorter schedule
    gaze_overrides: dict = dataclasses.field(default_factory=dict)
    # the global batch of every training (0 = the config's per-device batch x devices): the
    # per-device batch becomes global_batch / devices (the paper: 64 per V100 x 8 = 512)
    global_batch: int = 0
    # What this scale is and is not evidence of, printed at the top of RESULTS.md; formatted with
    # ``scale=`` this Scale, so the text cannot drift from the numbers it describes.
    note: str = ""


SCALES = {
    # CPU, minutes: 64 px (the smoke model's size), 8 demos (KnotTying 4 per subtask), 4 train steps,
    # 4 worlds, offline attention.
    "smoke": Scale(
        "smoke",
        ("pick",),
        {"pick": 8, "box_push": 8, "change_hands": 8, "knot_tying": 4},
        64,
        8,
        "smoke",
        {"train.max_steps": 4, "train.progress": False},
        4,
        None,
        2,
        True,
        eval_groups="shared",
        fast_compile=True,
        note="**Smoke scale: this exercises the pipeline, it is not evidence about the paper.** The models "
        "are trained for {scale.train_overrides[train.max_steps]} steps on {scale.image_size}-px images "
        "of a handful of demonstrations, so near-zero success and 'not reproduced' verdicts are "
        "expected.",
    ),
    # GPU: the paper's demo counts, 256 px, paper configs (RAdam lr 1e-5; 100 epochs, an assumption:
    # the paper gives no epoch count), 1024 worlds.
    "full": Scale(
        "full",
        ALL_TASKS,
        None,
        256,
        256,
        "",
        {},
        1024,
        None,
        256,
        False,
        eval_groups="per_model",
        global_batch=512,
        demo_compression="none",
        note="Full scale: paper demonstration counts, {scale.image_size}-px images, the paper's training "
        "configs at its global batch of {scale.global_batch} (unless overridden below), "
        "{scale.eval_episodes} evaluation initial positions per task. The epoch count (100) is our "
        "assumption: the paper gives none.",
    ),
    # CPU, <= 45 min on 2 cores, Pick only: a policy that learns (experiments/configs/pick.py:cpu
    # says what is smaller than the paper and why), the Transformer and the baseline, one seed,
    # closed loop on 256 fresh positions, learning curves inside training.
    "cpu": Scale(
        "cpu",
        ("pick",),
        {"pick": 256},
        64,
        64,
        "cpu",
        {},
        256,
        None,
        32,
        True,
        eval_groups="shared",
        seeds=(0,),
        models=("transformer", "baseline"),
        # the policies' 12,000 steps need a gaze network of 6,000 (docs/TRAINING.md, "Two budgets")
        gaze_overrides={"train.max_steps": 6000},
        note="**CPU scale: evidence that the pipeline learns, not about the paper's claims.** "
        "{scale.num_demos[pick]} Pick demonstrations at {scale.image_size} px (paper 1,030 at 256), "
        "the paper's widths (three conv blocks on the crop) trained for the `cpu` config's steps "
        "at lr 1e-3 (cosine), one seed, "
        "the Transformer and the baseline; closed loop on {scale.eval_episodes} fresh initial positions.",
    ),
    # GPU, ONE 10-minute call, Pick only: the paper's 1,030 demos at 256 px (uncompressed: the
    # loader then reads from the page cache instead of inflating gzip) and its three models, but
    # 2,000 steps (~1.5 epochs; the configs' assumed 100, the paper gives none) at lr 3e-4 (paper 1e-5), one seed, 1,024 evaluation
    # worlds, attention on 128 validation episodes (offline, as the paper's figures).
    "short": Scale(
        "short",
        ("pick",),
        None,
        256,
        256,
        "",
        {"train.max_steps": 2000, "optim.lr": 3e-4},
        1024,
        None,
        128,
        True,
        eval_groups="shared",
        demo_compression="none",
        seeds=(0,),
        note="**Short scale: the paper's data and models, but about 1.5% of its training budget "
        "({scale.train_overrides[train.max_steps]:,} steps at lr {scale.train_overrides[optim.lr]:g}; "
        "the configs: 100 epochs, our assumption as the paper gives no epoch count, at the paper's "
        "lr 1e-5) and one seed.** The verdicts are about these under-trained "
        "models, not about the paper's claims at its budget.",
    ),
}


def models_for(task: str, scale: "Scale | None" = None) -> tuple:
    """The models a scale trains for a task (the paper's by default; the Transformer first)."""
    from dail_jax.models import POLICY_NAMES  # transformer, baseline, baseline_gap

    paper = POLICY_NAMES if task == "pick" else POLICY_NAMES[:2]
    if scale is not None and scale.models:
        return tuple(m for m in paper if m in scale.models)
    return paper


def labels_for(task: str, seeds=SEEDS, scale: "Scale | None" = None):
    return [(m, s, f"{m}_s{s}") for m in models_for(task, scale) for s in seeds]


@dataclasses.dataclass(frozen=True)
class Unit:
    """One dataset and its models: a task, or (KnotTying) one subtask of it."""

    task: str
    subtask: str | None = None

    @property
    def key(self) -> str:
        return self.task if self.subtask is None else f"{self.task}/{self.subtask}"

    @property
    def task_overrides(self) -> dict:
        if self.subtask in (None, KNOT_FULL):  # the whole task (KnotTying: all four subtasks)
            return {}
        return {"init_subtask": self.subtask, "last_subtask": self.subtask}


def units_for(task: str) -> list:
    """A task's datasets: one, or for KnotTying one per subtask plus the full-episode one (KNOT_FULL)."""
    if task == "knot_tying":
        return [Unit(task, s) for s in KNOT_SUBTASKS] + [Unit(task, KNOT_FULL)]
    return [Unit(task)]


def eval_groups(scale: Scale, task: str) -> list:
    """(group name, [(model, seed, label)]) evaluated together in one stage."""
    labels = labels_for(task, scale.seeds, scale)
    if scale.eval_groups == "shared":
        return [("all", labels)]
    return [(m, [x for x in labels if x[0] == m]) for m in models_for(task, scale)]


# ------------------------------------------------------------------------------------- utils


def _atomic_write(path: str, text: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    io.write_text(path, text)  # temp + rename, ordinary permissions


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
    def __init__(self, out: str, unit: Unit):
        self.out = out
        self.unit = unit
        self.data = os.path.join(out, "data", f"{unit.key}.h5")

    def run(self, model, seed):
        return os.path.join(self.out, "runs", self.unit.key, f"{model}_s{seed}")

    def train_done(self, model, seed):
        return os.path.join(self.run(model, seed), "train_done.json")

    def eval(self, group: str):
        return os.path.join(self.out, "eval", self.unit.key, group)

    def attention(self, seed):
        return os.path.join(self.out, "attention", f"{self.unit.key.replace('/', '_')}_s{seed}")


# ------------------------------------------------------------------------ tasks and evaluation


def unit_task(unit: Unit):
    """The task object a unit's demos and evaluation use (KnotTying: its subtask range; the task's
    ``programmed_override`` adds the paper's programmed release, and the final tie when the range
    ends with release_and_pick)."""
    from dail_jax import tasks

    cfg = tasks.default_config(unit.task)
    for k, v in unit.task_overrides.items():
        setattr(cfg, k, v)
    return tasks.get_task(unit.task, cfg)


def shared_evaluator(task, configs: list, **kw):
    """One closed-loop Evaluator for several model configs of one image size: the policy is a
    ``lax.switch`` over the models on a replicated index passed with the params, so the physics,
    renderer and detectors (the slow part of every compile) are compiled once for all of them.
    Params: {"which": int32, "models": tuple of each config's params}; norm likewise."""
    import jax
    import jax.numpy as jnp
    from dail_jax.evaluation import core
    from dail_jax.models.pipeline import make_infer

    sizes = {int(c.dataset.image_size) for c in configs}
    if len(sizes) != 1:
        raise ReproduceError(
            f"models of one evaluation stage need one image size, got {sorted(sizes)}"
        )
    infers = [make_infer(c) for c in configs]

    def infer(params, image, left, right, norm, gaze=None):
        def branch(i):
            def f():
                o = infers[i](params["models"][i], image, left, right, norm["models"][i], gaze=gaze)
                return {k: o[k].astype(jnp.float32) for k in ("action", "gripper_logit", "gaze")}

            return f

        if len(infers) == 1:
            return branch(0)()
        return jax.lax.switch(params["which"], [branch(i) for i in range(len(infers))])

    return core.Evaluator(task, "model", model_config=configs[0], infer=infer, **kw)


def evaluate_checkpoints(
    task,
    ckpts: list,
    labels: list,
    starts,
    seeds,
    *,
    steps=None,
    video=0,
    progress=True,
    sources=None,
    initial_positions=None,
):
    """Like evaluation.run.evaluate for model checkpoints, but ONE compiled program for all of them.
    Returns (results, episode records, recordings) in run.evaluate's format."""
    from dail_jax.evaluation import core, report

    key = lambda c: (c["config"].model.to_json(), c["config"].gaze.to_json())
    configs, index = [], {}
    for c in ckpts:
        if key(c) not in index:
            index[key(c)] = len(configs)
            configs.append(c)
    ev = shared_evaluator(task, [c["config"] for c in configs], steps=steps, video=video)
    n = core.num_worlds(starts)
    blocks, outs, records, recs = [], [], [], {}
    t_all = time.perf_counter()
    for ck, label in zip(ckpts, labels):
        i = index[key(ck)]
        models = [ck if j == i else c for j, c in enumerate(configs)]
        params = {"which": np.asarray(i, np.int32), "models": tuple(m["params"] for m in models)}
        norm = {"models": tuple(m["norm"] for m in models)}
        out, rec, timing = ev.run(
            params, norm, starts, None, progress=progress, desc=f"eval {label}"
        )
        blk = {
            "label": label,
            "policy": "model",
            "checkpoint": ck["path"],
            "checkpoint_step": ck["step"],
            "model": ck["config"].model.name,
            "num_episodes": n,
        }
        blk.update(report.summarize(task, out, seeds))
        blk["wall_time"] = dict(
            timing, episodes_per_minute_run=n / max(timing["run_s"], 1e-9) * 60.0
        )
        blocks.append(blk)
        outs.append(out)
        records += report.episode_records(task, out, seeds, label, sources)
        if rec is not None:
            recs[label] = rec
    first = blocks[0]
    results = {
        "task": task.name,
        "policy": "model",
        "checkpoint": first["checkpoint"],
        "num_episodes": n,
        "seed": EVAL_SEED,
        "steps": ev.steps,
        "initial_positions": initial_positions or {"source": "given", "distinct": n},
        "programmed_switches": {
            k: v.item() for k, v in core.switch_values(ev.switch_defaults, None).items()
        },
        "subtasks": first["subtasks"],
        "all": first["all"],
        "metrics": first["metrics"],
        "failed_worlds": first["failed_worlds"],
        "wall_time": {
            "compile_s": ev.compile_s,
            "run_s": sum(b["wall_time"]["run_s"] for b in blocks),
            "total_s": time.perf_counter() - t_all,
            "programs_compiled": len(ev._compiled),
        },
        "device": core.device_info(),
        "models": blocks,
        "comparison": report.compare(task, outs, labels) if len(blocks) > 1 else [],
    }
    return results, records, recs


# ------------------------------------------------------------------------------------ stages


def demo_count(scale: Scale, unit: Unit) -> int:
    from dail_jax import tasks

    if scale.num_demos is not None and unit.task in scale.num_demos:
        return int(scale.num_demos[unit.task])
    return int(tasks.paper_demo_count(unit.task, unit.task_overrides))


def stage_demos(scale: Scale, p: Paths, progress: bool) -> dict:
    from dail_jax.data import generate as demos

    s = demos.generate(
        p.unit.task,
        demo_count(scale, p.unit),
        p.data,
        batch_size=scale.demo_batch,
        image_size=scale.image_size,
        seed=0,
        progress=progress,
        config_overrides=p.unit.task_overrides or None,
        compression=scale.demo_compression,
    )
    return {"line": s.line()}


def train_config(scale: Scale, unit: Unit, model: str, seed: int, data_path: str):
    from dail_jax.training.config import set_override, task_config

    arg = ",".join(x for x in (unit.subtask, scale.config_arg, model) if x)
    cfg = task_config(unit.task, arg)
    set_override(cfg, "dataset.path", os.path.abspath(data_path))
    set_override(cfg, "seed", str(seed))
    if scale.global_batch:
        import jax

        ndev = jax.device_count()
        if scale.global_batch % ndev:
            raise ReproduceError(
                f"the {scale.name} scale's global batch {scale.global_batch} is not divisible by "
                f"{ndev} devices"
            )
        set_override(cfg, "train.batch_size_per_device", str(scale.global_batch // ndev))
    for k, v in scale.train_overrides.items():
        set_override(cfg, k, str(v))
    return cfg


GAZE_RUN = "gaze"  # Paths.run(GAZE_RUN, seed): the gaze network every model of that seed uses


def gaze_config(scale: Scale, unit: Unit, seed: int, data_path: str):
    """The gaze network's run of one seed (``train.parts=gaze``): the same config, data, seed and
    batches as each model's, so its MDN is the one each model's joint run would have trained (the
    two networks have disjoint parameters, their own losses and RAdam's per-parameter steps; the
    MDN's init and the batch order depend on the seed only: tests/training/test_train.py checks the
    identity). Trained once instead of once per model; ``scale.gaze_overrides`` may give it a
    budget of its own."""
    from dail_jax.training.config import set_override

    cfg = train_config(scale, unit, models_for(unit.task, scale)[0], seed, data_path)
    fixed = {"train.parts": "gaze", "train.eval_every": "0", "train.best_by": "val_loss"}
    for k, v in {**scale.gaze_overrides, **fixed}.items():
        set_override(cfg, k, str(v))
    return cfg


def policy_config(scale: Scale, p: Paths, model: str, seed: int):
    """A model's run: its policy alone (``train.parts=policy``) on the seed's gaze network."""
    from dail_jax.training.config import set_override

    cfg = train_config(scale, p.unit, model, seed, p.data)
    set_override(cfg, "train.parts", "policy")
    set_override(cfg, "train.gaze_from", os.path.abspath(p.run(GAZE_RUN, seed)))
    return cfg


# The training data of the unit being trained: its gaze network and each model's policy read
# the same demonstrations, opened once (and, on an accelerator, put in its memory once: the
# trainer keeps the copy of the TrainData object it last placed). One entry.
_UNIT_DATA: dict = {}


def unit_data(cfg):
    """The TrainData of ``cfg.dataset``, shared by the runs of one unit while its file is unchanged."""
    from dail_jax.training.data import open_train_data

    st = os.stat(cfg.dataset.path) if cfg.dataset.path else None
    key = (cfg.dataset.to_json(), st and (st.st_size, st.st_mtime_ns))
    if _UNIT_DATA.get("key") != key:
        _UNIT_DATA.clear()
        _UNIT_DATA.update(key=key, data=open_train_data(cfg))
    return _UNIT_DATA["data"]


def _train(cfg, run_dir: str, p: Paths, progress: bool, done: str, extra: dict) -> dict:
    from dail_jax.evaluation.curve import learning_curve_hook
    from dail_jax.training import loop as train

    if not progress:
        with cfg.unlocked():
            cfg.train.progress = False
    t0 = time.perf_counter()
    # the curve's task: the run config's (config.run_task), the unit's task (tests/reproduce/test_reproduce.py)
    hook = learning_curve_hook(cfg, run_dir, progress=progress)
    summary = train.run(cfg, run_dir, data=unit_data(cfg), closed_loop=hook)
    info = {
        **extra,
        "parts": str(cfg.train.parts),
        "step": int(summary["step"]),
        "total_steps": int(summary["total_steps"]),
        "dataset_hash": summary["dataset_hash"],
        "stopped_by_time": int(summary["step"]) < int(summary["total_steps"]),
        "seconds": time.perf_counter() - t0,
        "lr": float(cfg.optim.lr),
        "optimizer": str(cfg.optim.name),
        "batch_size": int(cfg.train.batch_size_per_device),
        "num_epochs": int(cfg.train.num_epochs),
        "max_steps": int(cfg.train.max_steps),
        "val_loss": (summary.get("val") or {}).get("loss"),
        "best_step": summary.get("best_step"),
    }
    _json(done, info)
    return info


def stage_train_gaze(scale: Scale, p: Paths, seed: int, progress: bool) -> dict:
    cfg = gaze_config(scale, p.unit, seed, p.data)
    return _train(
        cfg, p.run(GAZE_RUN, seed), p, progress, p.train_done(GAZE_RUN, seed), {"seed": seed}
    )


def stage_train(scale: Scale, p: Paths, model: str, seed: int, progress: bool) -> dict:
    cfg = policy_config(scale, p, model, seed)
    info = {"model": model, "seed": seed, "gaze_from": str(cfg.train.gaze_from)}
    return _train(cfg, p.run(model, seed), p, progress, p.train_done(model, seed), info)


def stage_evaluate(
    scale: Scale, p: Paths, group: str, labels: list, progress: bool, video: int = 0
) -> dict:
    from dail_jax.evaluation import inputs, run

    _UNIT_DATA.clear()  # the trainings' demonstrations (and their device copy) are not needed here
    task = unit_task(p.unit)
    ckpts = [inputs.load_checkpoint(p.run(m, s), p.unit.task, m) for m, s, _ in labels]
    n = int(scale.eval_episodes)
    starts, seeds = inputs.random_starts(task, EVAL_SEED, n)
    results, records, recs = evaluate_checkpoints(
        task,
        ckpts,
        [lb for _, _, lb in labels],
        starts,
        seeds,
        steps=scale.eval_steps,
        video=video,
        progress=progress,
        sources=[f"random:{int(x)}" for x in seeds],
        initial_positions={"source": "random", "seed": EVAL_SEED, "distinct": n},
    )
    run.write_outputs(p.eval(group), task, results, records, recs)
    return {
        "num_episodes": n,
        "compile_s": results["wall_time"]["compile_s"],
        "run_s": results["wall_time"]["run_s"],
    }


def stage_attention(scale: Scale, p: Paths, seed: int, progress: bool) -> dict:
    from dail_jax.analysis import collect as aa
    from dail_jax.evaluation import inputs

    ck = inputs.load_checkpoint(p.run("transformer", seed), p.unit.task, "transformer")
    n = int(scale.attention_episodes)
    if scale.attention_offline:
        col = aa.collect_offline(p.unit.task, ck, p.data, n, progress=progress)
    else:
        task = unit_task(p.unit)
        starts, seeds = inputs.random_starts(task, EVAL_SEED, n)
        col = aa.collect_closed_loop(
            task, ck, starts, [f"random:{int(x)}" for x in seeds], progress=progress
        )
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
    """win / loss / tie of one comparison; an attention contrast (it has ``null_hi``) wins only when
    its CI is also above both nulls' CIs (``null_hi``: the higher upper bound; None = no null)."""
    lo, hi = c["ci95"]
    if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)):
        return "tie"
    if hi < 0:
        return "loss"
    if "null_hi" in c and (c["null_hi"] is None or lo <= c["null_hi"]):
        return "tie"
    return "win" if lo > 0 else "tie"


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


def unit_numbers(scale: Scale, out: str, unit: Unit) -> dict:
    """Per-model rates/metrics and the paper-direction paired comparisons of one unit, read from
    its evaluation outputs (results.json, episodes.jsonl) only."""
    p = Paths(out, unit)
    models, eps, first = {}, {}, None
    for group, _ in eval_groups(scale, unit.task):
        res = json.load(open(os.path.join(p.eval(group), "results.json")))
        first = first or res
        for m in res["models"]:
            models[m["label"]] = {
                "subtasks": m["subtasks"],
                "all": m["all"],
                "metrics": m["metrics"],
                "checkpoint_step": m["checkpoint_step"],
                "programmed": m.get("programmed", {}),
            }
        eps.update(_episodes(p.eval(group)))
    ref = [r.get("initial_position") for r in eps["transformer_s0"]]
    for label, rs in eps.items():
        if [r.get("initial_position") for r in rs] != ref:
            raise ReproduceError(
                f"{unit.key}: {label} was not evaluated on the same initial positions as "
                f"transformer_s0; delete {os.path.join(out, 'eval', unit.key)} and rerun"
            )
    subs = list(first["models"][0]["subtasks"])
    metric_names = list(first["models"][0]["metrics"])  # the task's report metrics (BoxPush errors)
    comps = []
    for opp in models_for(unit.task, scale)[1:]:
        for seed in scale.seeds:
            a, b = eps[f"transformer_s{seed}"], eps[f"{opp}_s{seed}"]
            if (
                unit.task == "box_push"
            ):  # claim (b) is about errors; lower is better: baseline - transformer > 0
                for m in metric_names:
                    va = np.array(
                        [np.nan if r["metrics"].get(m) is None else r["metrics"][m] for r in a],
                        float,
                    )
                    vb = np.array(
                        [np.nan if r["metrics"].get(m) is None else r["metrics"][m] for r in b],
                        float,
                    )
                    d = stats.bootstrap_median_diff(vb, va, seed=seed)
                    comps.append(
                        {
                            "vs": opp,
                            "seed": seed,
                            "what": f"median {m}",
                            "kind": "median_diff",
                            "diff": d["diff"],
                            "ci95": d["ci95"],
                        }
                    )
            else:
                for k in subs:
                    sa = np.array([r["subtasks"][k]["success"] for r in a])
                    sb = np.array([r["subtasks"][k]["success"] for r in b])
                    d = stats.paired_difference(sa, sb)
                    comps.append(
                        {
                            "vs": opp,
                            "seed": seed,
                            "what": f"{k} success",
                            "kind": "rate_diff",
                            "diff": d["diff"],
                            "ci95": d["ci95"],
                            "a_only": d["a_only"],
                            "b_only": d["b_only"],
                        }
                    )
    return {
        "task": unit.task,
        "subtasks": subs,
        "num_episodes": first["num_episodes"],
        "steps": first["steps"],
        "initial_positions": first["initial_positions"],
        "device": first["device"],
        "models": models,
        "programmed_switches": first.get("programmed_switches", {}),
        "comparisons": _clean(comps),
        "metric_names": metric_names,
    }


def task_numbers(scale: Scale, out: str, task_name: str) -> dict:
    """unit_numbers of a task; KnotTying's four subtask units merged into one table (its 'all'
    column is undefined: each subtask is evaluated in its own episodes)."""
    units = [
        u for u in units_for(task_name) if u.subtask != KNOT_FULL
    ]  # the one-policy unit: one_policy_numbers
    if len(units) == 1:
        return unit_numbers(scale, out, units[0])
    parts = {u.subtask: unit_numbers(scale, out, u) for u in units}
    one = next(iter(parts.values()))
    models = {}
    for label in one["models"]:
        models[label] = {
            "subtasks": {s: parts[s]["models"][label]["subtasks"][s] for s in parts},
            "all": None,
            "metrics": {},
            "checkpoint_step": {s: parts[s]["models"][label]["checkpoint_step"] for s in parts},
            "programmed": {s: parts[s]["models"][label]["programmed"] for s in parts},
        }
    return {
        "task": task_name,
        "subtasks": list(parts),
        "num_episodes": one["num_episodes"],
        "steps": {s: parts[s]["steps"] for s in parts},
        "initial_positions": one["initial_positions"],
        "device": one["device"],
        "models": models,
        "programmed_switches": {s: parts[s]["programmed_switches"] for s in parts},
        "comparisons": [c for s in parts for c in parts[s]["comparisons"]],
        "metric_names": [],
    }


def one_policy_numbers(scale: Scale, out: str) -> dict:
    """KnotTying as one task (KNOT_ONE): the full-episode unit's numbers, subtasks scored cumulatively."""
    nb = unit_numbers(scale, out, Unit("knot_tying", KNOT_FULL))
    return dict(nb, task=KNOT_ONE)


def attention_numbers(out: str, task_name: str, seeds=SEEDS) -> list:
    comps = []
    for seed in seeds:
        path = os.path.join(Paths(out, Unit(task_name)).attention(seed), "attention.json")
        if not os.path.exists(path):
            continue
        a = json.load(open(path))
        for c in a["contrasts"]:
            nulls = c.get("null") or {}
            comps.append(
                {
                    "task": task_name,
                    "seed": seed,
                    "what": c["name"],
                    "kind": "z_diff",
                    "diff": c["mean"],
                    "ci95": c["ci95"],
                    "n": c["n"],
                    "mode": a["mode"],
                    "parts": [
                        {"what": p["name"], "diff": p["mean"], "ci95": p["ci95"]}
                        for p in c.get("parts", [])
                    ],
                    "nulls": {k: {"diff": v["mean"], "ci95": v["ci95"]} for k, v in nulls.items()},
                    "null_hi": c.get("null_ci95_hi"),
                }
            )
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


def _rate_cell(s):
    return (
        "n/a"
        if s is None
        else f"{_pct(s['success_rate'])} [{_pct(s['ci95'][0])}, {_pct(s['ci95'][1])}]"
    )


def _run_dataset_hash(run_dir: str) -> str | None:
    """The dataset hash in a training run's newest checkpoint metadata (None if none is there)."""
    import glob

    metas = sorted(
        glob.glob(os.path.join(run_dir, "checkpoints", "*", "*", "meta", "metadata")),
        key=lambda f: int(f.split(os.sep)[-3]) if f.split(os.sep)[-3].isdigit() else -1,
    )
    for f in reversed(metas):
        try:
            return json.load(open(f))["dataset"]["hash"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return None


def claim_sentence(key: str, comps: list, ran: bool = False) -> str:
    """``ran``: the claim's task has results, but nothing to compare (e.g. one model trained)."""
    task, text = CLAIMS[key]
    v = claim_verdict(comps)
    if not comps:
        if ran:
            return (
                f"**Claim ({key}) not tested**: {text} — {task} ran, but with no model to compare the "
                f"Transformer with (train a baseline: --models transformer,baseline)."
            )
        return f"**Claim ({key}) not run**: {text} — no {task or 'attention'} results in this run."
    o = [_outcome(c) for c in comps]
    pct = comps[0]["kind"] == "rate_diff"
    best = max(comps, key=lambda c: -1e9 if c["diff"] is None else c["diff"])
    worst = min(comps, key=lambda c: 1e9 if c["diff"] is None else c["diff"])
    desc = lambda c: (
        f"{c['what']} vs {c['vs']} seed {c['seed']}"
        if "vs" in c
        else f"{c['task']} {c['what']} seed {c['seed']}"
    )
    return (
        f"**Claim ({key}) {v}**: {text} — {o.count('win')} of {len(o)} paired comparisons have a 95% CI "
        f"above 0 in the paper's direction, {o.count('loss')} below, {o.count('tie')} include 0 "
        f"(largest {desc(best)}: {_ci_str(best, pct)}; smallest {desc(worst)}: {_ci_str(worst, pct)})."
    )


def build_report(
    scale: Scale,
    out: str,
    task_names,
    stage_log: list,
    json_name: str = "RESULTS.json",
    figures: dict | None = None,
) -> tuple[str, dict]:
    """RESULTS.md text and the JSON it is computed from: every number in the tables and every
    verdict is read from the stage outputs under ``out``."""
    numbers = {t: task_numbers(scale, out, t) for t in task_names}
    if "knot_tying" in task_names:
        numbers[KNOT_ONE] = one_policy_numbers(scale, out)
    train_info = {}
    for t in task_names:
        for u in units_for(t):
            for s in scale.seeds:  # the gaze network each model of seed s trained its policy on
                gaze_done = Paths(out, u).train_done(GAZE_RUN, s)
                if os.path.exists(gaze_done):
                    train_info[f"{u.key}/{GAZE_RUN}_s{s}"] = json.load(open(gaze_done))
            for m, s, label in labels_for(t, scale.seeds, scale):
                info = json.load(open(Paths(out, u).train_done(m, s)))
                info.setdefault("dataset_hash", _run_dataset_hash(Paths(out, u).run(m, s)))
                train_info[f"{u.key}/{label}"] = info
    att = [
        c for t in task_names if t != "knot_tying" for c in attention_numbers(out, t, scale.seeds)
    ]
    claims = {}
    for key, (task, _) in CLAIMS.items():
        comps = att if key == "d" else (numbers[task]["comparisons"] if task in numbers else [])
        claims[key] = {
            "verdict": claim_verdict(comps),
            "comparisons": comps,
            "sentence": claim_sentence(key, comps, ran=task in numbers),
        }
    L = [
        f"# Reproduction results ({scale.name} scale)",
        "",
        f"Generated by `python -m experiments.reproduce --scale {scale.name} --tasks {','.join(task_names)}"
        + (f" --models {','.join(scale.models)}" if scale.models else "")
        + (f" --seeds {','.join(str(x) for x in scale.seeds)}" if scale.seeds != SEEDS else "")
        + (" --no-attention" if not scale.attention_episodes else "")
        + "` from the "
        f"numbers in `{json_name}` beside this file; the verdicts are computed, not written by hand (rule: a paired "
        "comparison counts as a win when its 95% CI is above 0 in the paper's direction, an attention contrast "
        "when its CI is also above both nulls' CIs; a claim is *reproduced* "
        "when all its comparisons are wins, *not reproduced* when none is, *mixed* otherwise).",
        "",
    ]
    if scale.note:
        L += [scale.note.format(scale=scale), ""]
    if scale.train_overrides:
        L += [
            "Training overrides of this run (after each model's config): "
            + ", ".join(f"`{k}={v}`" for k, v in scale.train_overrides.items())
            + ".",
            "",
        ]
    if scale.gaze_overrides:
        L += [
            "The gaze networks' runs (`train.parts=gaze`, one per seed, shared by its models), "
            "after those: "
            + ", ".join(f"`{k}={v}`" for k, v in scale.gaze_overrides.items())
            + ".",
            "",
        ]
    L += ["## Claims", ""] + [claims[k]["sentence"] for k in CLAIMS] + [""]
    L += [
        "## Training budgets",
        "",
        "| task/model | optimizer | lr | batch/device | epochs | max steps | steps run | val loss | dataset |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for k, v in train_info.items():
        L.append(
            f"| {k} | {v['optimizer']} | {v['lr']:g} | {v['batch_size']} | {v['num_epochs']} | "
            f"{v['max_steps'] or '-'} | {v['step']} | {_num(v['val_loss'], '{:.4g}')} | {v.get('dataset_hash') or '?'} |"
        )
    L += [
        "",
        "The paper gives no epoch count: the configs' epochs are our assumption (docs/REPRODUCE.md, "
        '"Differences from the paper", lists this and every other difference).',
        "",
    ]
    for t in task_names:
        for u in units_for(t):
            hashes = {
                v.get("dataset_hash") for k, v in train_info.items() if k.startswith(u.key + "/")
            }
            if len(hashes) > 1:
                L += [
                    f"**{u.key}: the models were trained on different demonstration files** (hashes "
                    f"{', '.join(sorted(str(h) for h in hashes))}: the demos were generated again in a later call "
                    "and came out different), so their comparison is also one of data draws.",
                    "",
                ]
    for t, nb in numbers.items():
        ip = nb["initial_positions"]
        steps = nb["steps"]
        steps_txt = (
            ", ".join(f"{s} {n}" for s, n in steps.items())
            if isinstance(steps, dict)
            else str(steps)
        )
        L += [
            f"## {t}",
            "",
            f"Paper: {PAPER[t]['text']}.",
            "",
            f"Ours: {nb['num_episodes']} episodes from {ip.get('distinct')} distinct {ip.get('source')} initial "
            f"positions (sampler seed {ip.get('seed')}), the same for every model; {steps_txt} control steps; "
            f"device {nb['device']['platform']} x{nb['device']['count']}.",
            "",
        ]
        if t == "knot_tying":
            sw = sorted({k for v in nb["programmed_switches"].values() for k in v})
            L += [
                "One dataset and one model per subtask (as the paper recorded them); each subtask is evaluated in its "
                "own episodes, started from the scripted expert's pre-rolled state at the start of that subtask (the "
                "paper ran the subtask models one after another in one trial), so there is no 'all' rate. Programmed "
                f"actions applied on top of the policy (the paper's release and final tie): {', '.join(sw) or 'none'}. "
                f"One policy for the whole task is the next section ({KNOT_ONE}).",
                "",
            ]
        if t == KNOT_ONE:
            L += [
                "One policy per model for all four subtasks, trained on full-episode demonstrations (each holds all four "
                "subtasks: the union of the four subtask datasets) and evaluated in full episodes from the initial layout, "
                "subtasks scored cumulatively, with the programmed release and final tie.",
                "",
            ]
        if figures and t in figures:
            L += [f"![{t} success]({figures[t]})", ""]
        L += [
            "Success rate (95% Wilson interval):",
            "",
            "| model | " + " | ".join(nb["subtasks"]) + " | all |",
            "|---" * (len(nb["subtasks"]) + 2) + "|",
        ]
        for label, m in nb["models"].items():
            cells = [_rate_cell(m["subtasks"][k]) for k in nb["subtasks"]] + [_rate_cell(m["all"])]
            L.append(f"| {label} | " + " | ".join(cells) + " |")
        L.append("")
        if nb["metric_names"]:
            paper = PAPER[t]["numbers"] or {}
            L += [
                "Median errors (paper Table II vs ours, median [IQR]):",
                "",
                "| model | "
                + " | ".join(f"{m} (paper)" + f" | {m} (ours)" for m in nb["metric_names"])
                + " |",
                "|---" * (2 * len(nb["metric_names"]) + 1) + "|",
            ]
            for label, m in nb["models"].items():
                base = label.rsplit("_s", 1)[0]
                cells = []
                for k in nb["metric_names"]:
                    s = m["metrics"].get(k, {})
                    cells.append(_num(paper.get(base, {}).get(k)))
                    cells.append(
                        f"{_num(s.get('median'))} [{_num((s.get('iqr') or [None])[0])}, "
                        f"{_num((s.get('iqr') or [None, None])[1])}]"
                    )
                L.append(f"| {label} | " + " | ".join(cells) + " |")
            L.append("")
        pct = any(c["kind"] == "rate_diff" for c in nb["comparisons"])
        L += [
            "Paired differences on the same initial positions ("
            + (
                "Transformer − other, success rate, Newcombe 95% CI"
                if pct
                else "other − Transformer, median error, paired bootstrap 95% CI"
            )
            + "):",
            "",
            "| vs | seed | what | diff [95% CI] | outcome |",
            "|---|---|---|---|---|",
        ]
        for c in nb["comparisons"]:
            L.append(
                f"| {c['vs']} | {c['seed']} | {c['what']} | {_ci_str(c, pct)} | {_outcome(c)} |"
            )
        L.append("")
    if att:
        L += [
            "## Attention (claim d)",
            "",
            "Per-episode mean of the z-normalised rollout weights (Abnar & Zuidema rollout, paper's W sums), "
            "95% CI over episodes; figures in `attention/<task>_s<seed>/`. One contrast per task: the paper's "
            "two statements per task (Pick: apple left − right, orange right − left; BoxPush: Set arms − image, "
            "Push image − arms) are one statistic after z-normalising each episode (the second is the first "
            "times n₁/n₂ in every episode), so their mean is counted once and the parts are shown beside it. "
            "Nulls: *random init*, the same analysis of a freshly initialised Transformer of the same config "
            "(the trained gaze MDN kept) on the same inputs and labels; *shuffled boundaries*, the trained "
            "model's attention with each episode's subtask boundaries redrawn uniformly at random (order kept). "
            "A contrast is a win only when its CI is above 0 and above both nulls' CIs.",
            "",
            "| task | seed | mode | contrast | mean [95% CI] | parts | null: random init | null: shuffled boundaries "
            "| episodes | outcome |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for c in att:
            parts = "; ".join(f"{p['what']} {_ci_str(p, False)}" for p in c.get("parts", [])) or "-"
            nulls = [
                _ci_str(c["nulls"][k], False) if k in c.get("nulls", {}) else "not computed"
                for k in ATTENTION_NULLS
            ]
            L.append(
                f"| {c['task']} | {c['seed']} | {c['mode']} | {c['what']} | {_ci_str(c, False)} | {parts} | "
                + " | ".join(nulls)
                + f" | {c['n']} | {_outcome(c)} |"
            )
        L.append("")
    curves = []
    for name, png in learning_curve_files(scale, out, task_names).items():
        linked = (figures or {}).get("curves", {}).get(name) or os.path.relpath(png, out)
        curves.append((name, linked, json.load(open(png[:-4] + ".json"))))
    if curves:
        L += [
            "## Learning curves",
            "",
            "Closed-loop success during training on fixed positions (`train.eval_every`; "
            "each run's figure is linked):",
            "",
            "| run | positions | "
            + " | ".join(f"point {i}" for i in range(max(len(c[2]["points"]) for c in curves)))
            + " |",
            "|---|---|" + "---|" * max(len(c[2]["points"]) for c in curves),
        ]
        for name, png, doc in curves:
            cells = [
                f"{p['step']}: " + " / ".join(f"{100 * v:.0f}%" for v in p["success"].values())
                for p in doc["points"]
            ]
            L.append(
                f"| [{name}]({png}) | {doc['episodes']} (seed {doc['seed']}) | "
                + " | ".join(cells)
                + " |"
            )
        L += ["", "(cells: step: " + " / ".join(curves[0][2]["subtasks"]) + ")", ""]
    missing = [t for t in ALL_TASKS if t not in numbers]
    if missing:
        L += ["## Not run", "", "Tasks not in this run: " + ", ".join(missing) + ".", ""]
    L += ["## Stages", "", "| stage | status | seconds |", "|---|---|---|"]
    L += [f"| {s['stage']} | {s['status']} | {s.get('seconds', 0):.1f} |" for s in stage_log]
    data = {
        "scale": scale.name,
        "tasks": list(task_names),
        "paper": PAPER,
        "numbers": numbers,
        "training": train_info,
        "attention": att,
        "claims": claims,
    }
    return "\n".join(L) + "\n", data


def learning_curve_files(scale: Scale, out: str, task_names) -> dict:
    """{"<unit>/<label>": learning_curve.png} of the runs that have one (and its .json)."""
    found = {}
    for t in task_names:
        for u in units_for(t):
            for m, sd, label in labels_for(t, scale.seeds, scale):
                png = os.path.join(Paths(out, u).run(m, sd), "learning_curve.png")
                if os.path.isfile(png) and os.path.isfile(png[:-4] + ".json"):
                    found[f"{u.key}/{label}"] = png
    return found


def write_figures(numbers: dict, fig_dir: str, rel_to: str, curves: dict | None = None) -> dict:
    """One success-rate bar chart per task (all models, 95% Wilson whiskers) -> {task: relative
    path}; the runs' learning curves (``curves``: name -> png) are copied beside them, so the
    report is self-contained wherever it is written -> under key "curves": {name: relative path}."""
    import shutil
    from dail_jax.evaluation import plots

    os.makedirs(fig_dir, exist_ok=True)
    out = {"curves": {}}
    for name, png in (curves or {}).items():
        dst = os.path.join(fig_dir, name.replace("/", "_") + "_learning_curve.png")
        shutil.copyfile(png, dst)
        out["curves"][name] = os.path.relpath(dst, rel_to)
    for t, nb in numbers.items():
        blocks = [
            {
                "label": label,
                "num_episodes": nb["num_episodes"],
                "subtasks": {k: m["subtasks"][k] for k in nb["subtasks"]},
            }
            for label, m in nb["models"].items()
        ]
        path = os.path.join(fig_dir, f"{t}_success.png")
        with io.atomic_file(path) as tmp:
            plots.success_plot(tmp, t, blocks)
        out[t] = os.path.relpath(path, rel_to)
    return out


# ---------------------------------------------------------------------------------- pipeline


def stages(scale: Scale, out: str, task_names, progress: bool, video: int = 0):
    """(name, done-path, fn) in order; a stage is skipped when its done-path exists."""
    for t in task_names:
        for u in units_for(t):
            p = Paths(out, u)
            readers = [p.train_done(m, s) for m, s, _ in labels_for(t, scale.seeds, scale)]
            if t != "knot_tying" and scale.attention_offline and scale.attention_episodes:
                readers += [os.path.join(p.attention(s), "attention.json") for s in scale.seeds]
            # the demos are only read by training and offline attention: once those are done (e.g. a
            # run copied back with --resume-from), they are not generated again
            done = p.data if not all(os.path.exists(r) for r in readers) else readers[0]
            yield f"{u.key}/demos", done, (lambda p=p: stage_demos(scale, p, progress))
            for s in scale.seeds:
                models_done = [p.train_done(m, s) for m in models_for(t, scale)]
                # read only by the models' trainings: once they are done it is not trained again
                gaze_done = p.train_done(GAZE_RUN, s)
                yield (
                    f"{u.key}/train/{GAZE_RUN}_s{s}",
                    gaze_done if not all(map(os.path.exists, models_done)) else models_done[0],
                    (lambda p=p, s=s: stage_train_gaze(scale, p, s, progress)),
                )
            for m, s, label in labels_for(t, scale.seeds, scale):
                yield (
                    f"{u.key}/train/{label}",
                    p.train_done(m, s),
                    (lambda p=p, m=m, s=s: stage_train(scale, p, m, s, progress)),
                )
            for g, labels in eval_groups(scale, t):
                yield (
                    f"{u.key}/evaluate/{g}",
                    os.path.join(p.eval(g), "results.json"),
                    (
                        lambda p=p, g=g, labels=labels: stage_evaluate(
                            scale, p, g, labels, progress, video
                        )
                    ),
                )
            if (
                t == "knot_tying" or not scale.attention_episodes
            ):  # claim (d) is about Pick and BoxPush
                continue
            for s in scale.seeds:
                yield (
                    f"{u.key}/attention/transformer_s{s}",
                    os.path.join(p.attention(s), "attention.json"),
                    (lambda p=p, s=s: stage_attention(scale, p, s, progress)),
                )


def _key_values(flag: str, pairs) -> dict:
    out = {}
    for kv in pairs:
        k, sep, v = kv.partition("=")
        if not sep or not k:
            raise ReproduceError(f"{flag} expects KEY=VALUE (a training config field), got {kv!r}")
        out[k] = v
    return out


def customise(
    scale: Scale,
    models=None,
    seeds=None,
    train_sets=(),
    attention: bool = True,
    gaze_sets=(),
    eval_groups: str | None = None,
) -> Scale:
    """The scale with other models, seeds, or extra training overrides (``KEY=VALUE`` strings,
    applied after the scale's own; they are part of the report's header); ``gaze_sets``: the
    same for the gaze network's run only, after those; ``attention=False`` drops the attention
    stages (claim (d) then has no comparisons); ``eval_groups``: shared | per_model."""
    extra = _key_values("--train-set", train_sets)
    gaze = _key_values("--gaze-set", gaze_sets)
    if eval_groups not in (None, "shared", "per_model"):
        raise ReproduceError(f"--eval-groups must be shared or per_model, got {eval_groups!r}")
    paper = models_for("pick")  # every model of the paper (Pick has all three)
    for m in models or ():
        if m not in paper:
            raise ReproduceError(f"--models: unknown model {m!r}; valid: {', '.join(paper)}")
    return dataclasses.replace(
        scale,
        models=tuple(models) if models else scale.models,
        seeds=tuple(int(x) for x in seeds) if seeds else scale.seeds,
        train_overrides={**scale.train_overrides, **extra},
        gaze_overrides={**scale.gaze_overrides, **gaze},
        attention_episodes=scale.attention_episodes if attention else 0,
        eval_groups=eval_groups or scale.eval_groups,
    )


def resume_from(src: str, out: str) -> int:
    """Copy a previous work directory's outputs (e.g. unpacked from a GPU call's tarball) into
    ``out`` without replacing anything there; the stages they complete are then skipped and a
    checkpointed training continues. Returns the number of files copied."""
    import shutil

    if not os.path.isdir(src):
        raise ReproduceError(f"--resume-from {src}: not a directory")
    n = 0
    for root, _, files in os.walk(src):
        rel = os.path.relpath(root, src)
        for f in files:
            dst = os.path.join(out, rel, f)
            if not os.path.exists(dst):
                os.makedirs(os.path.dirname(dst), exist_ok=True)
                shutil.copy2(os.path.join(root, f), dst)
                n += 1
    return n


def run(
    scale_name: "str | Scale",
    out: str,
    task_names=None,
    *,
    progress: bool = True,
    results_path: str | None = None,
    log=print,
    video: int = 0,
    max_seconds: float | None = None,
    force_report: bool = False,
) -> dict:
    """Run the missing stages, then (re)write the report. ``scale_name``: a name of SCALES or a
    Scale (``customise``). With ``max_seconds`` no stage is STARTED after that much time; the
    result then has finished=False and no report (run again)."""
    if isinstance(scale_name, Scale):
        scale = scale_name
    elif scale_name not in SCALES:
        raise ReproduceError(f"unknown --scale {scale_name!r}; valid: {', '.join(SCALES)}")
    else:
        scale = SCALES[scale_name]
    from dail_jax import tasks

    task_names = tuple(task_names or scale.tasks)
    for t in task_names:
        if t not in tasks.task_names():
            raise ReproduceError(
                f"task {t!r} is not available; valid: {', '.join(tasks.task_names())}"
            )
    if video < 0:
        raise ReproduceError(f"--video must be >= 0, got {video}")
    results_path = results_path or os.path.join(out, "RESULTS.md")
    stage_log = []
    t_start = time.perf_counter()
    for name, done, fn in stages(scale, out, task_names, progress, video):
        if os.path.exists(done):
            stage_log.append({"stage": name, "status": "skipped (outputs exist)"})
            log(f"[skip] {name}: {done} exists")
            continue
        if max_seconds is not None and time.perf_counter() - t_start > max_seconds:
            log(
                f"[stop] {max_seconds:.0f} s budget spent before {name}; run the same command again to continue"
            )
            return {"stages": stage_log, "finished": False, "results": None, "json": None}
        log(f"[run]  {name}")
        t0 = time.perf_counter()
        info = fn()
        stage_log.append(
            {"stage": name, "status": "ran", "seconds": time.perf_counter() - t0, "info": info}
        )
        log(f"[ok]   {name} ({time.perf_counter() - t0:.1f} s)")
    json_path = os.path.splitext(results_path)[0] + ".json"
    if (
        not force_report
        and os.path.exists(results_path)
        and os.path.exists(json_path)
        and all(s["status"] != "ran" for s in stage_log)
    ):
        stage_log.append({"stage": "report", "status": "skipped (outputs exist)"})
        log(f"[skip] report: {results_path} exists")
        return {"stages": stage_log, "finished": True, "results": results_path, "json": json_path}
    t0 = time.perf_counter()
    stage_log.append({"stage": "report", "status": "ran", "seconds": 0.0})
    res_dir = os.path.dirname(os.path.abspath(results_path))
    numbers = {t: task_numbers(scale, out, t) for t in task_names}
    figures = write_figures(
        numbers,
        os.path.splitext(os.path.abspath(results_path))[0] + "_figures",
        res_dir,
        curves=learning_curve_files(scale, out, task_names),
    )
    md, data = build_report(scale, out, task_names, stage_log, os.path.basename(json_path), figures)
    data["stages"] = stage_log
    _json(json_path, data)
    _atomic_write(results_path, md)
    stage_log[-1]["seconds"] = time.perf_counter() - t0
    log(f"[done] {results_path}")
    return {"stages": stage_log, "finished": True, "results": results_path, "json": json_path}


def main(argv=None) -> int:
    import argparse
    import sys

    p = argparse.ArgumentParser(
        prog="python -m experiments.reproduce",
        description="The paper's experiments stage by stage (demos -> train x seeds -> evaluate on the same "
        "initial positions -> attention -> RESULTS.md). Stages whose outputs exist are skipped.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
        "  python -m experiments.reproduce --scale smoke --tasks pick --video 1   # `make run`: CPU, minutes\n"
        "  python -m experiments.reproduce --scale smoke --tasks knot_tying       # CPU, long (see docs)\n"
        "  timeout 590 python -m experiments.reproduce --scale full --out runs/reproduce --max-seconds 420\n"
        "      # GPU: repeat until it prints 'results:' (docs/REPRODUCE.md)",
    )
    p.add_argument(
        "--scale",
        default="smoke",
        choices=tuple(SCALES),
        help="smoke: CPU, minutes; full: the paper's sizes (GPU); short: Pick at the paper's sizes, "
        "2,000 train steps, one seed (GPU)",
    )
    p.add_argument(
        "--tasks",
        default=None,
        help=f"comma list of {', '.join(ALL_TASKS)} (default: smoke pick; full all four)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="work directory for data/runs/eval/attention "
        "(default: out/reproduce_smoke or out/reproduce_full)",
    )
    p.add_argument(
        "--results",
        default=None,
        help="RESULTS markdown path (default: smoke OUT/RESULTS.md; full docs/RESULTS.md)",
    )
    p.add_argument(
        "--video",
        type=int,
        default=0,
        metavar="K",
        help="evaluation MP4s of the first K episodes per model (eval/<task>/<group>/videos/)",
    )
    p.add_argument(
        "--max-seconds",
        type=float,
        default=None,
        help="start no new stage after this many seconds (exit 3: run again to continue)",
    )
    p.add_argument(
        "--force-report", action="store_true", help="rewrite RESULTS.md even if no stage ran"
    )
    p.add_argument(
        "--no-fast-compile",
        action="store_true",
        help="smoke: keep XLA's backend optimisation on (slower compiles, faster physics)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars (logs, CI)")
    p.add_argument(
        "--models", default=None, help="comma list of the models to train (default: the scale's)"
    )
    p.add_argument(
        "--seeds", default=None, help="comma list of training seeds (default: the scale's)"
    )
    p.add_argument(
        "--train-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="training config override for every model, after the scale's (repeatable), "
        "e.g. --train-set train.max_steps=5000",
    )
    p.add_argument(
        "--gaze-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="training config override for the gaze networks' runs only, after --train-set "
        "(repeatable), e.g. --gaze-set train.max_steps=3000",
    )
    p.add_argument(
        "--eval-groups",
        default=None,
        choices=("shared", "per_model"),
        help="shared: one evaluation stage (one compiled program) per task for all its models; "
        "per_model: one stage per model (default: the scale's; full: per_model)",
    )
    p.add_argument(
        "--no-attention", action="store_true", help="skip the attention stages (claim (d))"
    )
    p.add_argument(
        "--resume-from",
        default=None,
        metavar="DIR",
        help="copy DIR's outputs (a previous --out, e.g. unpacked from a GPU call) into --out first: "
        "finished stages are skipped, a checkpointed training continues",
    )
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    if SCALES[a.scale].fast_compile and not a.no_fast_compile:
        runtime.add_xla_flags(FAST_COMPILE_XLA_FLAGS, unless="xla_backend_optimization_level")
    out = a.out or os.path.join("out", f"reproduce_{a.scale}")
    results = a.results or (os.path.join("docs", "RESULTS.md") if a.scale == "full" else None)
    task_names = [t for t in (a.tasks or "").split(",") if t] or None
    from dail_jax.evaluation.core import EvalError

    t0 = time.perf_counter()
    try:
        split = lambda x: [v for v in (x or "").split(",") if v]
        scale = customise(
            SCALES[a.scale],
            split(a.models),
            split(a.seeds),
            a.train_set,
            attention=not a.no_attention,
            gaze_sets=a.gaze_set,
            eval_groups=a.eval_groups,
        )
        if a.resume_from:
            print(
                f"resume: {resume_from(a.resume_from, out)} files copied from {a.resume_from} into {out}"
            )
        r = run(
            scale,
            out,
            task_names,
            progress=not a.no_progress,
            results_path=results,
            video=a.video,
            max_seconds=a.max_seconds,
            force_report=a.force_report,
        )
    except (ReproduceError, EvalError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not r["finished"]:
        print(f"not finished after {time.perf_counter() - t0:.0f} s: run the same command again")
        return 3
    print(f"results: {r['results']} ({r['json']}) in {time.perf_counter() - t0:.0f} s")
    return 0
