"""The batched closed-loop evaluator: every world in ONE jitted ``lax.scan`` over control steps.

Per control step, for all worlds at once::

    render head_left -> infer (gaze MDN -> foveate -> policy) -> [programmed override]
        -> Env.step (Cartesian controller + physics) -> Task.update (the experts' detectors)

The action source is the only thing that differs between ``model`` (the learned pipeline,
``models.pipeline.make_infer``), ``expert`` (the task's scripted expert), ``zero`` and
``random``; env, detectors, override hook and scan are the same code. ``model`` renders;
the scripted sources render only the worlds recorded for video.

Brax style: ``Evaluator`` is built once per (task, source, model config) and compiled once per
chunk shape, as three programs: the reset (initial positions -> the scan's first carry) and the
final metrics, by default on the host's CPU, and the scan itself on the devices (``Program``).
Params, normalisation stats and override switches are call ARGUMENTS, so several checkpoints
with the same config share one compiled program. Worlds are sharded over all local devices with
a 1-D ``Mesh`` along the world axis; N worlds run as ``ceil(N / chunk)`` calls of the same
program (the last one padded), so N is not limited by device memory.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm import tqdm

from dail_jax.models.pipeline import denormalize_action, make_infer, normalize_action

from dail_jax.sim import render as render_lib
from dail_jax.tasks import base
from dail_jax.tasks import gaze as gaze_lib

# The action-override protocol lives with the tasks (tasks/overrides.py; KnotTying's two next to
# its release rule), so tasks never import the evaluator; re-exported so evaluation.core.<name> works.
from dail_jax.tasks.knot_tying import ReleaseOverride, StretchTieOverride  # noqa: F401
from dail_jax.tasks.overrides import (  # noqa: F401
    ActionOverride,
    ComposedOverride,
    IdlePartnerOverride,
    switch_values,
    task_override,
)

try:
    from jax.extend.core import Var as _JaxprVar
except ImportError:  # jax before jax.extend.core
    from jax.core import Var as _JaxprVar

SOURCES = ("model", "expert", "random", "zero", "replay")
GAZE_SOURCES = (
    "model",
    "true",
)  # model: the MDN's prediction; true: the task's synthetic operator gaze
SCRIPTED = ("expert", "random", "zero")  # one compiled program; the source is a runtime switch
# The named scopes of the control step (``jax.named_scope`` in ``_program``, ``_sense``, ``_render``
# and the model pipeline): a compiled op's name starts with the scopes it ran in, outermost first.
# "policy" holds "mdn" and "crop_policy" for the model source.
STEP_SCOPES = (
    "synthetic_gaze",
    "camera",
    "policy",
    "mdn",
    "crop_policy",
    "controller",
    "substeps",
    "detectors",
)
CPU_CHUNK = 64  # CPU MJX batches stay small; hangs seen at >= 32 were XLA:CPU's scheduler (dail_jax/runtime.py)
MAX_CHUNK_PER_DEVICE = 4096
MEMORY_FRACTION = 0.6  # of the device's bytes_limit a chunk may plan to use
# Worlds per gaze-MDN + policy call inside a step (``Evaluator.policy_worlds``, ``map_worlds``):
# the MDN's activations on the 256^2 images are the loop's largest buffers, about 4 MiB a world on
# XLA:CPU (docs/EVALUATION.md, "Memory"); in chunks of 256 only one chunk's are live at a time.
POLICY_WORLDS = 256
# XLA options for the closed-loop program per platform (``jax.stages.Lowered.compile``'s
# compiler_options: DebugOptions fields by name); ``Evaluator(compiler_options=...)`` replaces them.
# GPU: skipping LLVM's expensive passes cut XLA's compile of the 1,024-world Pick program by 8-10 %
# on two H100 hosts (37.3 -> 33.4 s, 75.4 -> 69.1 s) at the same run time (31.2 vs 31.3 s); the
# other options tried (no autotuning, no Triton GEMMs, CUDA-graph while loops) gained less or ran
# slower. Compiling the LLVM modules on one thread per host core cut it by 14 % more on an H200 host
# (58.2 -> 50.2 s, run 27.7 s both; one run each). docs/EVALUATION.md, "Compile time". A default
# this jax's XLA does not know is dropped with a warning (options get renamed and removed).
COMPILER_OPTIONS: dict[str, dict[str, Any]] = {
    "cpu": {},
    "gpu": {
        "xla_llvm_disable_expensive_passes": True,
        "xla_gpu_force_compilation_parallelism": len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else (os.cpu_count() or 1),
    },
}


class EvalError(ValueError):
    """Bad evaluation input; ``str(err)`` is one actionable line (the CLI prints it and exits 2)."""


# --------------------------------------------------------------------------------------- starts


@struct.dataclass
class Starts:
    """Initial positions of a batch of worlds (leading axis = world)."""

    init: base.Init
    qvel: (
        jax.Array
    )  # (B, nv) initial joint velocities (datasets store them; NaN here = a broken world)
    key: (
        jax.Array
    )  # (B, 2) uint32 episode key; split like tasks.rollout: (init, reset, noise, policy)


def take(starts: Starts, idx) -> Starts:
    idx = np.asarray(idx)
    return jax.tree.map(lambda x: np.asarray(x)[idx], starts)


def num_worlds(starts: Starts) -> int:
    return int(np.shape(starts.key)[0])


# ------------------------------------------------------------------------------------ evaluator


@dataclasses.dataclass
class Program:
    """One chunk size's compiled evaluation, called as one function: ``reset`` (starts -> the
    scan's first carry and the per-step keys), ``loop`` (the ``lax.scan`` over control steps ->
    the last carry) and ``finish`` (the last carry -> per-episode results).

    Why three: the two ends are about a third of the closed loop's operations (the reset's
    ``mjx.kinematics`` and the tasks' initialisation, the final metrics) but run once per
    episode. As their own programs they compile on the host's CPU in threads while XLA compiles
    the loop for the devices, and the devices' compile, which is what a cold evaluation waits
    for, gets that much smaller (docs/EVALUATION.md, "Compile time"). The carry (~42 KB a world
    for Pick) is copied to the devices and back.
    """

    reset: Any  # jax.stages.Compiled: starts -> ((env state, task state, override carry), keys (B, T, 2))
    loop: Any  # jax.stages.Compiled: (params, norm, carry, keys, switches, which) -> (last carry*, recordings)
    finish: Any  # jax.stages.Compiled: last carry* -> results (*: only the leaves the metrics read)
    ends_sharding: Any
    loop_sharding: Any

    def memory_analysis(self):
        """The loop's (what needs the devices' memory; the reset's is freed before it runs)."""
        return self.loop.memory_analysis()

    def __call__(self, params, norm, starts: Starts, switches, which):
        carry, keys = self.reset(jax.device_put(starts, self.ends_sharding))
        carry, keys = jax.device_put((carry, keys), self.loop_sharding)
        last, rec = self.loop(
            params, norm, carry, keys, switches, which
        )  # the leaves ``finish`` reads
        return self.finish(jax.device_put(last, self.ends_sharding)), rec


@dataclasses.dataclass
class Lowering:
    """``Program``'s three lowered parts (``jax.stages.Lowered``), e.g. to count their operations."""

    reset: Any
    loop: Any
    finish: Any


def random_action(task, key):
    """Uniform within the experts' per-step limits; close is a fair coin per arm."""
    cfg = task.config
    k_a, k_c = jax.random.split(key)
    lim = jnp.asarray(([cfg.max_dpos] * 3 + [cfg.max_drot] * 3 + [cfg.max_dgrip]) * 2, jnp.float32)
    action = lim * jax.random.uniform(k_a, (14,), jnp.float32, -1.0, 1.0)
    return action, jax.random.bernoulli(k_c, 0.5, (2,)).astype(jnp.float32)


class Evaluator:
    """Built once per (task, source, model config); ``run(params, norm, starts, switches)``.

    ``video`` > 0 records frames and gaze of the first ``video`` worlds of every chunk (only the
    first chunk's are fetched): rendered at the model's image size, or ``video_size`` for the
    scripted sources.

    ``ends_on_host``: run the reset and final-metrics programs on the host's CPU (default) or on
    the devices. The default is the devices for a task whose reset steps the physics (KnotTying's
    pre-roll to a later subtask, ``preroll_steps`` > 0), which the host would be slow at.
    """

    # worlds per gaze-MDN + policy call inside a control step (``_act_model``); None/0 = all at once
    policy_worlds: int | None = POLICY_WORLDS

    def __init__(
        self,
        task,
        source: str = "model",
        *,
        model_config=None,
        steps: int | None = None,
        video: int = 0,
        video_size: int = 128,
        devices: Sequence | None = None,
        block_size: int | None = 4096,
        render_worlds: int | None = 32,
        render_split: bool = render_lib.SPLIT_GROUPS,
        render_cull: int = 0,
        override: ActionOverride | None | bool = True,
        infer: Callable | None = None,
        compiler_options: dict[str, Any] | None = None,
        ends_on_host: bool | None = None,
        gaze_source: str = "model",
    ):
        if source not in SOURCES:
            raise EvalError(f"unknown policy {source!r}; valid: {', '.join(SOURCES)}")
        if gaze_source not in GAZE_SOURCES:
            raise EvalError(
                f"unknown gaze source {gaze_source!r}; valid: {', '.join(GAZE_SOURCES)}"
            )
        self.gaze_source = gaze_source
        if source == "model" and model_config is None:
            raise EvalError("policy 'model' needs a checkpoint (pass --checkpoint DIR)")
        self.task = task
        self.env = task.env
        self.source = source
        if steps is not None and int(steps) < 1:
            raise EvalError(f"steps must be >= 1, got {steps} (None: the task's episode length)")
        self.steps = int(task.episode_steps if steps is None else steps)
        self.video = int(video)
        self.override = task_override(task) if override is True else (override or None)
        self.switch_defaults = dict(self.override.switch_defaults) if self.override else {}
        self.switch_names = tuple(self.switch_defaults)
        m = task.env.mj_model
        cam_name = task.config.gaze.camera
        # render.Scene.split_groups; render_cull: Scene.cull_tile (tile culling, same pixels; 0 off)
        self.scene = render_lib.Scene.create(m, split_groups=render_split, cull_tile=render_cull)
        self.block_size = block_size
        self.render_worlds = (
            render_worlds  # worlds per camera call (render.render_batch: bounds its compile)
        )
        self.model_config = model_config
        if source == "model":
            self.image_size = int(model_config.dataset.image_size)
            # ``infer`` replaces the model's own step (same signature as make_infer's), e.g. a
            # lax.switch over several models so one compiled program serves them all (reproduce)
            self.infer = infer or make_infer(model_config)
        else:
            self.image_size = int(video_size)
            self.infer = None
        self.camera = render_lib.Camera.create(m, cam_name, self.image_size, self.image_size)
        self.devices = list(devices) if devices is not None else jax.local_devices()
        platform = self.devices[0].platform
        self.compiler_options = dict(
            COMPILER_OPTIONS.get(platform, {}) if compiler_options is None else compiler_options
        )
        self._default_options = compiler_options is None
        self.mesh = Mesh(np.asarray(self.devices), ("world",))
        self.replicated = NamedSharding(self.mesh, P())
        self.sharded = NamedSharding(self.mesh, P("world"))
        if ends_on_host is None:
            ends_on_host = not getattr(task, "preroll_steps", 0)
        try:
            host = jax.devices("cpu")[0]
        except RuntimeError:  # JAX_PLATFORMS without cpu: the ends stay on the devices
            host, ends_on_host = None, False
        self.ends_on_host = bool(ends_on_host)
        self.ends_sharding = (
            jax.sharding.SingleDeviceSharding(host) if self.ends_on_host else self.sharded
        )
        self._reset_jit = jax.jit(self._begin)
        self._finish_reads: list[bool] | None = (
            None  # per carry leaf (set when the finish is lowered)
        )
        self._jit = jax.jit(
            self._program,
            in_shardings=(
                self.replicated,
                self.replicated,
                self.sharded,
                self.sharded,
                self.replicated,
                self.replicated,
            ),
        )
        self._compiled: dict[int, Program] = {}
        self.compile_s = 0.0

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    # ---------------------------------------------------------------------------- program
    def _render(self, data):
        """RGB of a batch of worlds (leading axis)."""
        with jax.named_scope("camera"):
            rgb, _ = render_lib.render_batch(
                self.camera, self.scene, data, self.block_size, self.render_worlds
            )
        return rgb

    # The control step in pieces, composed by the scan body (one XLA program: compiling the pieces
    # as separate programs at once did not shorten the compile on an H200, docs/EVALUATION.md).
    def _begin(self, starts: Starts):
        """Worlds at their initial positions; (carry, per-step keys (B, T, 2))."""
        task, v = self.task, jax.vmap
        ks = v(lambda k: jax.random.split(k, 4))(
            starts.key
        )  # (B, 4, 2): init, reset, noise, policy
        s, ts = v(task.reset_from_init)(starts.init, ks[:, 1])
        s = s.replace(data=s.data.replace(qvel=starts.qvel.astype(s.data.qvel.dtype)))
        oc = v(self.override.init)(s, ts) if self.override else ()
        return (s, ts, oc), v(lambda k: jax.random.split(k, self.steps))(ks[:, 3])

    def _sense(self, s, ts):
        """The task's synthetic gaze advances; the model source also renders head_left and reads the
        arm states; a scripted source renders only the recorded worlds. -> (ts, gaze, image, arm)."""
        task, env, v = self.task, self.env, jax.vmap
        gcfg = task.config.gaze
        with jax.named_scope("synthetic_gaze"):
            target = v(task.gaze_target)(s, ts)
            g_synth, gs = v(lambda d, st, tg: gaze_lib.step(gcfg, env, d, st, tg))(
                s.data, ts.gaze, target
            )
        ts = ts.replace(gaze=gs)
        if self.source == "model":
            return ts, g_synth, self._render(s.data), v(env.arm_states)(s.data)
        frames = self._render(jax.tree.map(lambda x: x[: self.video], s.data)) if self.video else ()
        return ts, g_synth, frames, ()

    def _act_model(self, params, norm, rgb, arm, g_synth):
        """The model's step (gaze MDN -> foveate -> policy) in ``lax.map`` steps of
        ``policy_worlds`` worlds (``map_worlds``): the MDN's activations on the full images are the
        step's largest buffers, so only one chunk's are live at a time."""

        def one(x):
            rgb, arm, gaze = x
            out = self.infer(params, rgb, arm[:, :10], arm[:, 10:], norm, gaze=gaze)
            return (
                out["action"].astype(jnp.float32),
                (out["gripper_logit"] > 0.0).astype(jnp.float32),
                out["gaze"].astype(jnp.float32),
            )

        return map_worlds(
            one, (rgb, arm, g_synth if self.gaze_source == "true" else None), self.policy_worlds
        )

    def _act_scripted(self, s, ts, keys, t, which, g_synth):
        task, v = self.task, jax.vmap
        k_t = keys[:, t]
        b = k_t.shape[0]
        # `which` is one replicated scalar (not per world), so this is a real conditional: only the
        # chosen source runs.
        action, close = jax.lax.switch(
            which,
            [
                lambda s, ts, k: v(task.expert)(s, ts, k),
                lambda s, ts, k: v(lambda kk: random_action(task, kk))(k),
                lambda s, ts, k: (jnp.zeros((b, 14), jnp.float32), jnp.zeros((b, 2), jnp.float32)),
            ],
            s,
            ts,
            k_t,
        )
        return action, close, g_synth

    def _act_replay(self, params, norm, t, g_synth):
        """Recorded labels (``params``: action (B, T, 14) physical units, close (B, T, 2)) through a
        policy's output path: normalised with the checkpoint's statistics when ``norm`` is given and
        mapped back, as the model's output is; after the recording ends the arms hold still."""
        T = params["action"].shape[1]
        inside = t < T
        ti = jnp.minimum(t, T - 1)
        action = params["action"][:, ti].astype(jnp.float32)
        if norm:
            action = denormalize_action(normalize_action(action, norm), norm)
        close = params["close"][:, ti].astype(jnp.float32)
        # past the end: zero motion, grippers keep the last close signal (a held object stays held)
        return jnp.where(inside, action, 0.0), close, g_synth

    def _control(self, switches, s, ts, oc, action, close):
        """Programmed override, then the Cartesian controller: -> (override carry, ctrl (B, nu))."""
        if self.override:
            action, close, oc = jax.vmap(self.override.apply, in_axes=(None, 0, 0, 0, 0, 0))(
                switches, s, ts, oc, action, close
            )
        return oc, jax.vmap(self.env.control)(s.data, action, close)

    def _substeps(self, data, ctrl):
        return jax.vmap(self.env.substeps)(data, ctrl)

    def _settle(self, s, ts, d1):
        s = jax.vmap(self.env.settle)(s, d1)
        return s, jax.vmap(self.task.update)(s, ts)

    def _advance(self, switches, s, ts, oc, action, close):
        """One control step after the action: override + controller, the physics substeps, the
        detectors, each in its named scope (STEP_SCOPES) -> (s, ts, override carry)."""
        with jax.named_scope("controller"):
            oc, ctrl = self._control(switches, s, ts, oc, action, close)
        with jax.named_scope("substeps"):
            d1 = self._substeps(s.data, ctrl)
        with jax.named_scope("detectors"):
            s, ts = self._settle(s, ts, d1)
        return s, ts, oc

    def _finish(self, s, ts, oc):
        """The last carry -> per-episode results (its own program: ``Program``)."""
        v = jax.vmap
        # "achieved"/"first_step": the scored successes (tasks.base.score_step: cumulative and
        # persistent), what every rate reports; "latched"/"latched_step": condition met at any step
        return {
            "achieved": ts.success,
            "first_step": ts.success_step,
            "latched": ts.achieved,
            "latched_step": ts.first_step,
            "failed": s.failed,
            "fail_reason": s.fail_reason,
            "steps_run": s.step,
            "metrics": v(self.task.metrics)(s, ts),
            "events": v(self.override.events)(oc) if self.override else {},
        }

    def _program(self, params, norm, carry, keys, switches, which):
        K = self.video

        def body(carry, t):
            # The named scopes (STEP_SCOPES) label the step's parts in the compiled program's op
            # names, so a profile attributes each kernel (benchmarks/trace_step.py)
            s, ts, oc = carry
            ts, g_synth, img, arm = self._sense(s, ts)
            with jax.named_scope("policy"):
                if self.source == "model":
                    action, close, gaze = self._act_model(params, norm, img, arm, g_synth)
                elif self.source == "replay":
                    action, close, gaze = self._act_replay(params, norm, t, g_synth)
                else:
                    action, close, gaze = self._act_scripted(s, ts, keys, t, which, g_synth)
            rec = {"frames": img[:K], "gaze": gaze[:K]} if K else {}
            s, ts, oc = self._advance(switches, s, ts, oc, action, close)
            return (s, ts, oc), rec

        last, rec = jax.lax.scan(body, carry, jnp.arange(self.steps, dtype=jnp.int32))
        return self._for_finish(last), rec

    def _for_finish(self, last):
        """The loop's last carry, cut to the leaves the finish reads. An output keeps its whole
        computation alive, and the rest of the carry is otherwise dead code after the last step
        (2.8k more operations for Pick when the whole carry was returned)."""
        return [x for x, r in zip(jax.tree.leaves(last), self._finish_reads) if r]

    # ---------------------------------------------------------------------------- compile
    def lower_reset(self, starts: Starts, chunk: int):
        """The reset program for ``chunk`` worlds, traced and lowered (``jax.stages.Lowered``)."""
        return self._reset_jit.lower(
            jax.tree.map(
                lambda x: jax.ShapeDtypeStruct(
                    (chunk,) + np.shape(x)[1:], np.asarray(x).dtype, sharding=self.ends_sharding
                ),
                starts,
            )
        )

    def _carry_like(self, reset_lowered, sharding):
        """Abstract (carry, keys) as the reset returns them, placed with ``sharding``."""
        return jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(
                x.shape, x.dtype, sharding=sharding, weak_type=getattr(x, "weak_type", False)
            ),
            reset_lowered.out_info,
        )

    def lower_finish(self, reset_lowered):
        """The final-metrics program for the carry that ``reset_lowered`` returns; it takes the
        carry's leaves that the metrics read (``_finish_reads``, from its jaxpr), in order."""
        carry = self._carry_like(reset_lowered, self.ends_sharding)[0]
        leaves, tree = jax.tree.flatten(carry)
        jaxpr = jax.make_jaxpr(lambda c: self._finish(*c))(carry).jaxpr
        read = {
            v for e in jaxpr.eqns for v in e.invars if isinstance(v, _JaxprVar)
        }  # (not literals)
        read |= {v for v in jaxpr.outvars if isinstance(v, _JaxprVar)}
        self._finish_reads = [v in read for v in jaxpr.invars]

        def finish(used):
            it = iter(used)  # the leaves it does not read are never looked at: zeros stand in
            return self._finish(
                *tree.unflatten(
                    [
                        next(it) if r else jnp.zeros(x.shape, x.dtype)
                        for x, r in zip(leaves, self._finish_reads)
                    ]
                )
            )

        return jax.jit(finish).lower([x for x, r in zip(leaves, self._finish_reads) if r])

    def lower_loop(self, params, norm, reset_lowered):
        """The step loop for the carry that ``reset_lowered`` returns, traced and lowered."""
        sd = lambda x, sh: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype, sharding=sh)
        if self._finish_reads is None:  # the loop returns what the finish reads
            self.lower_finish(reset_lowered)
        carry, keys = self._carry_like(reset_lowered, self.sharded)
        return self._jit.lower(
            jax.tree.map(lambda x: sd(x, self.replicated), params),
            jax.tree.map(lambda x: sd(x, self.replicated), norm),
            carry,
            keys,
            {
                k: jax.ShapeDtypeStruct((), v.dtype, sharding=self.replicated)
                for k, v in switch_values(self.switch_defaults, None).items()
            },
            jax.ShapeDtypeStruct((), np.int32, sharding=self.replicated),
        )

    def compile(self, params, norm, starts: Starts, chunk: int) -> Program:
        """Lower + compile for ``chunk`` worlds (a multiple of the device count); cached per chunk."""
        if chunk not in self._compiled:
            t0 = time.perf_counter()
            self._compiled[chunk], _ = self.compile_with_lowering(params, norm, starts, chunk)
            self.compile_s += time.perf_counter() - t0
        return self._compiled[chunk]

    def compile_with_lowering(
        self, params, norm, starts: Starts, chunk: int
    ) -> tuple[Program, Lowering]:
        """``Program`` for ``chunk`` worlds (not cached) and what it was compiled from. The two ends
        compile in threads (XLA lets go of the GIL) while the loop is traced and compiled."""
        reset = self.lower_reset(starts, chunk)
        finish = self.lower_finish(reset)  # before the loop: it sets which leaves the loop returns
        with ThreadPoolExecutor(2) as pool:
            ends = [pool.submit(self._compile_end, low) for low in (reset, finish)]
            loop = self.lower_loop(params, norm, reset)
            loop_compiled = self._compile_lowered(loop)
            reset_compiled, finish_compiled = (f.result() for f in ends)
        return (
            Program(
                reset_compiled, loop_compiled, finish_compiled, self.ends_sharding, self.sharded
            ),
            Lowering(reset, loop, finish),
        )

    def _compile_end(self, lowered):
        # on the host it gets the host's options; on the devices, the loop's
        return lowered.compile() if self.ends_on_host else self._compile_lowered(lowered)

    def _compile_lowered(self, lowered):
        try:
            return lowered.compile(self.compiler_options or None)
        except jax.errors.JaxRuntimeError as e:
            unknown = re.search(r"No such compile option: '([^']+)'", str(e))
            if unknown and self._default_options and unknown.group(1) in self.compiler_options:
                warnings.warn(
                    f"this jax's XLA has no compile option {unknown.group(1)!r}; compiling without it"
                )
                self.compiler_options.pop(
                    unknown.group(1), None
                )  # (the reset may compile in another thread)
                return self._compile_lowered(lowered)
            if self.compiler_options and "INVALID_ARGUMENT" in str(e) and "option" in str(e):
                raise EvalError(
                    f"bad XLA compiler option in {self.compiler_options}: {str(e).splitlines()[0]}"
                ) from None
            raise

    def choose_chunk(self, params, norm, starts: Starts, n: int, chunk: int | None = None) -> int:
        """Worlds per call. Given: rounded up to the device count. Auto: CPU -> CPU_CHUNK per
        process; accelerators -> the largest power-of-two chunk (<= MAX_CHUNK_PER_DEVICE per
        device, <= n) whose compiled program's memory_analysis fits MEMORY_FRACTION of the smallest
        device's bytes_limit (halving and recompiling only when it does not)."""
        d = self.num_devices
        up = lambda x: int(math.ceil(x / d) * d)
        if chunk:
            return up(min(int(chunk), up(n)))
        if self.devices[0].platform == "cpu":
            return up(min(CPU_CHUNK, n))
        c = up(min(MAX_CHUNK_PER_DEVICE * d, 2 ** int(math.ceil(math.log2(max(n, 1))))))
        limit = _bytes_limit(self.devices)
        while True:
            compiled = self.compile(params, norm, starts, c)
            need = _program_bytes(compiled)
            if limit is None or need is None or need <= MEMORY_FRACTION * limit or c <= d:
                return c
            del self._compiled[c]
            c = up(c // 2)

    # -------------------------------------------------------------------------------- run
    def run(
        self,
        params,
        norm,
        starts: Starts,
        switches: dict | None = None,
        *,
        chunk: int | None = None,
        progress: bool = True,
        desc: str = "eval",
        source: str | None = None,
    ):
        """Evaluate every world of ``starts``; returns (host numpy results, recordings, timing).

        ``source``: for a scripted evaluator, any of SCRIPTED (same compiled program)."""
        source = source or self.source
        if (source == "model") != (self.source == "model"):
            raise EvalError(
                f"this evaluator was built for {self.source!r}; build another for {source!r}"
            )
        which = np.asarray(SCRIPTED.index(source) if source in SCRIPTED else 0, np.int32)
        params = params if params is not None else {}
        norm = norm if norm is not None else {}
        sw = switch_values(self.switch_defaults, switches)
        n = num_worlds(starts)
        c0 = self.compile_s
        if self.source == "replay":
            if any(np.shape(params.get(k, ()))[:1] != (n,) for k in ("action", "close")):
                raise EvalError(
                    "policy 'replay' needs params {'action': (N, T, 14), 'close': (N, T, 2)} for the N worlds"
                )
            # the recording is per world, so the program is compiled for one chunk's rows of it
            # (no memory search: a replay is a diagnostic of a few hundred worlds at most)
            c = self.choose_chunk(
                params,
                norm,
                starts,
                n,
                chunk or (CPU_CHUNK if self.devices[0].platform == "cpu" else n),
            )
            rows = lambda idx: jax.tree.map(lambda x: np.asarray(x)[idx], params)
            compiled = self.compile(rows(np.minimum(np.arange(c), n - 1)), norm, starts, c)
        else:
            c = self.choose_chunk(params, norm, starts, n, chunk)
            compiled = self.compile(params, norm, starts, c)
        params_d = jax.device_put(params, self.replicated)
        norm_d = jax.device_put(norm, self.replicated)
        sw_d = jax.device_put(sw, self.replicated)
        which_d = jax.device_put(which, self.replicated)
        outs, rec0 = [], None
        t0 = time.perf_counter()
        nchunks = int(math.ceil(n / c))
        for i in tqdm(
            range(nchunks), desc=desc, unit="chunk", disable=not progress, dynamic_ncols=True
        ):
            idx = np.arange(i * c, (i + 1) * c)
            valid = int(min(c, n - i * c))
            idx = np.where(
                idx < n, idx, idx[0]
            )  # pad the last chunk with copies of its first world
            if self.source == "replay":  # this chunk's rows of the recording
                params_d = jax.device_put(rows(idx), self.replicated)
            out, rec = compiled(params_d, norm_d, take(starts, idx), sw_d, which_d)
            out = jax.tree.map(lambda x: np.asarray(x)[:valid], jax.device_get(out))
            outs.append(out)
            if i == 0 and self.video:
                rec0 = jax.tree.map(np.asarray, jax.device_get(rec))
        run_s = time.perf_counter() - t0
        result = jax.tree.map(lambda *xs: np.concatenate(xs, 0), *outs)
        timing = {
            "compile_s": self.compile_s - c0,
            "run_s": run_s,
            "chunk_size": c,
            "num_chunks": nchunks,
        }
        if rec0 is not None:
            k = min(self.video, n)
            rec0 = {
                "frames": np.swapaxes(rec0["frames"][:, :k], 0, 1),
                "gaze": np.swapaxes(rec0["gaze"][:, :k], 0, 1),
            }
        return result, rec0, timing


# the camera's world chunking, shared with the model's step (``Evaluator.policy_worlds``)
map_worlds = render_lib.map_worlds


def run_recorded(ev: Evaluator, ckpt: dict, starts: Starts, which: int = 0) -> dict:
    """All ``starts`` through the program of ``ev``, an Evaluator subclass whose scan returns
    per-step records (trace, DAgger), in one call (padded to a multiple of the
    device count with copies of the first world); -> {name: (worlds, steps, ...) numpy array}."""
    n = num_worlds(starts)
    chunk = int(np.ceil(n / ev.num_devices) * ev.num_devices)
    program = ev.compile(ckpt["params"], ckpt["norm"], starts, chunk)
    if chunk != n:
        starts = take(starts, np.concatenate([np.arange(n), np.zeros(chunk - n, int)]))
    put = lambda x: jax.device_put(x, ev.replicated)
    _, rec = program(
        put(ckpt["params"]),
        put(ckpt["norm"]),
        starts,
        put(switch_values(ev.switch_defaults, None)),
        put(np.int32(which)),
    )
    return {k: np.swapaxes(np.asarray(x), 0, 1)[:n] for k, x in jax.device_get(rec).items()}


def _bytes_limit(devices):
    try:
        lims = [d.memory_stats().get("bytes_limit") for d in devices]
    except Exception:  # CPU and some backends have no memory_stats
        return None
    lims = [x for x in lims if x]
    return min(lims) * 1.0 if lims else None


def _program_bytes(compiled):
    try:
        m = compiled.memory_analysis()
        return float(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
    except Exception:
        return None


def device_info(devices=None) -> dict:
    devices = list(devices) if devices is not None else jax.local_devices()
    return {
        "platform": devices[0].platform,
        "count": len(devices),
        "kinds": sorted({d.device_kind for d in devices}),
        "jax": jax.__version__,
    }


def stablehlo_ops(text: str) -> int:
    """Operations in a lowered program's StableHLO text (``jax.stages.Lowered.as_text()``): what XLA
    compiles, as one number (the 2-core CPU's compile time followed it: docs/EVALUATION.md,
    "Compile time")."""
    return len(
        re.findall(r'= "?[a-z_]+\.[a-z_]+', text)
    )  # results of ops: "%x = stablehlo.add ..."


_DOT = re.compile(
    r"stablehlo\.dot_general .*?(?:batching_dims = \[([\d, ]*)\] x \[([\d, ]*)\], )?"
    r"contracting_dims = \[([\d, ]*)\] x \[([\d, ]*)\].*: \(tensor<([\dx]*)x[a-z]+\d*>, "
    r"tensor<([\dx]*)x[a-z]+\d*>\)"
)


def gemm_shaped_dots(text: str, threshold: int = 100) -> int:
    """Dots in StableHLO ``text`` that XLA:GPU hands to a GEMM (Triton or cuBLAS, autotuned per
    shape) instead of its own loop emitters: neither operand a vector (both keep a free dimension)
    and (lhs free size + rhs free size) * contracting size >= ``threshold``
    (``xla_gpu_gemm_rewrite_size_threshold``, 100). Under a vmap, a product with a constant is one:
    the world axis is its rows."""

    def dims(spec):
        return [int(x) for x in spec.split(",")] if spec and spec.strip() else []

    n = 0
    for m in _DOT.finditer(text):
        lb, rb, lc, rc = (dims(g) for g in m.groups()[:4])
        ls, rs = (dims(g.replace("x", ",")) for g in m.groups()[4:])
        lfree = [ls[i] for i in range(len(ls)) if i not in lb + lc]
        rfree = [rs[i] for i in range(len(rs)) if i not in rb + rc]
        size = (math.prod(lfree) + math.prod(rfree)) * math.prod(ls[i] for i in lc)
        n += bool(lfree and rfree and size >= threshold)
    return n
