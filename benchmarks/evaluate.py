"""Closed-loop evaluation throughput and memory: Pick with the Transformer, vs a CPU MuJoCo peer.

    python benchmarks/evaluate.py --cpu-worlds 256 --workers 16    # accelerator: paper config (256 px), N = 256, 1024, 4096, 300 steps
    python benchmarks/evaluate.py --sizes 8,16 --cpu-worlds ''     # CPU: the defaults there are N = 8, 16 and 5 steps
    python benchmarks/evaluate.py --smoke --sizes 4,16 --steps 5 --cpu-worlds 4,16 --cpu-steps 3   # 64 px smoke widths
    python benchmarks/evaluate.py --no-full --cpu-worlds '' --parts mdn,crop_policy   # two parts alone

JAX rows (the device JAX picks; random-init params: throughput does not depend on the weights):
  full      ``evaluation.core.Evaluator`` with policy 'model': render head_left -> gaze MDN ->
            foveate -> Transformer -> Cartesian controller -> physics -> detectors, one jitted
            lax.scan over ``--steps`` control steps, N worlds in one chunk.
The parts of that step, each timed alone in a scan of the same length (``_scan_time``), chosen
with ``--parts`` (default all, in this order; ``--no-components`` = none). Each consumes inputs
that change every step (nudged by 1e-7, or its own output fed back), so XLA cannot hoist it out
of the loop:
  camera        ``render_batch`` of head_left, in the evaluator's chunks of worlds (geom poses
                nudged per step).
  policy        ``make_infer`` (gaze MDN -> foveated crop -> policy) on N images (nudged per step
                by the action), in the evaluator's chunks of ``policy_worlds`` worlds
                (``core.map_worlds``): mdn + crop+policy.
    mdn         the same call keeping only its gaze: the gaze MDN on the global images (+ the
                state normalisation and the mixture's gaze); XLA drops the crop and policy as
                dead code.
    crop+policy the same call with ``gaze=`` given (fed back from the action each step), keeping
                only the action: the foveated crop + the policy network; the MDN is dead code.
  physics       ``vmap(env.step)`` with zero actions: controller + substeps.
    controller  ``vmap(env.control)``: paper action -> TCP targets -> DLS IK -> actuator command
                (qpos nudged per step, the command fed back as ctrl).
    substeps    ``vmap(env.physics)`` with the command held: ``Env.substeps`` (the 20 MJX
                substeps and the one that refreshes the derived fields) + ``Env.settle`` (the
                non-finite check), what ``env.step`` runs after the controller.
  detectors     ``vmap(task.update)``, what the evaluator's ``_settle`` runs per step: the
                task's detectors, the success scoring and the expert's phase machine (the
                env-state leaves it reads, found from its jaxpr, nudged per step).
The leaves (camera, mdn, crop+policy, controller, substeps, detectors) cover the step but for
the task's synthetic gaze and the arm states (Pick has no programmed override); policy and
physics are their composites, timed as one program so the leaves can be checked against them.
One table, one row per (path, N): compile s (lower + XLA compile; persistent cache OFF unless
--cache, so the cold number), run s (one batch of N episodes of --steps steps, best of --reps
for the parts), env-steps/s = N * steps / run s, episodes/min, "XLA MiB/w" = the compiled loop's
memory_analysis() (arguments + outputs + temporaries, what ``Evaluator.choose_chunk`` plans with)
per world, "XLA GiB" the same in all, "peak GiB" = the device's ``memory_stats()``
peak_bytes_in_use after the row (the process's peak so far, so rows run in increasing N; "-"
where the backend has no memory stats, e.g. the CPU), "share" = the part's run time as a share of
the sum of the leaf parts that ran (a composite stands in for its leaves where they did not all
run; a share in brackets is not in the sum). A "check" line per N compares the leaves with their
composite: run s, and XLA's flops (``cost_analysis``), which match where each part computes
what it claims. A program that does not fit the device prints its XLA plan and "OOM".
``full+compile`` = compile + run of the full row.

CPU peer (what one would otherwise write): one ``mujoco.MjData`` per world, split over worker
processes (one per core, ``--workers``, each owning its worlds for the run), each stepping its worlds with plain MuJoCo (numpy
Cartesian controller = ``controller.solve_ik`` numpy path, 20 ``mj_step`` per control step);
the main process renders all N images with the pure-JAX camera on the JAX **CPU** backend and
runs one batched policy call per step on the JAX CPU backend. The three stages run one after
the other each step (no pipelining); detectors are not evaluated on this path. Its time is
measured over ``--cpu-steps`` steps and scaled to ``--steps`` (linear in steps).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time

import _common  # first: the checkout on sys.path, XLA's flags before JAX
# isort: split

import numpy as np  # noqa: E402


def xla_option(s: str) -> tuple[str, object]:
    """KEY=VALUE -> (key, bool | int | float | str), as jax.stages.Lowered.compile's compiler_options take them."""
    key, sep, val = s.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(
            f"expected KEY=VALUE like xla_gpu_autotune_level=0, got {s!r}"
        )
    if val.lower() in ("true", "false"):
        return key, val.lower() == "true"
    for cast in (int, float):
        try:
            return key, cast(val)
        except ValueError:
            pass
    return key, val


# ----------------------------------------------------------------------------- CPU peer worker

_W = {}


def _worker_init(xml, impratio):
    import mujoco
    from dail_jax.sim import constants as C
    from dail_jax.sim import mujoco_cpu

    m = mujoco_cpu.load_model(xml)
    if impratio:
        m.opt.impratio = float(impratio)
    act = mujoco.mjtObj.mjOBJ_ACTUATOR
    _W.update(
        m=m,
        datas=[],
        arm_qadr=np.stack([mujoco_cpu.arm_qpos_adr(m, a) for a in C.ARMS]),
        finger_qadr=np.stack([mujoco_cpu.finger_qpos_adr(m, a) for a in C.ARMS]),
        arm_act=np.stack([mujoco_cpu.ids(m, act, C.arm_joints(a)) for a in C.ARMS]),
        finger_act=np.stack([mujoco_cpu.ids(m, act, C.finger_joints(a)) for a in C.ARMS]),
    )


def _observe(d):
    import mujoco
    from dail_jax.sim import kinematics as K
    from dail_jax.sim import constants as C

    m = _W["m"]
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    q = d.qpos[_W["arm_qadr"]]
    g = K.gripper_angle_from_travel(d.qpos[_W["finger_qadr"]].mean(-1), np)
    arm = [
        K.pose_to_arm_state(*K.tcp_pose_and_jacobian(a, q[i], np)[:2], g[i], np)
        for i, a in enumerate(C.ARMS)
    ]
    return (
        np.concatenate(arm).astype(np.float32),
        d.geom_xpos.copy(),
        d.geom_xmat.copy(),
        d.cam_xpos.copy(),
        d.cam_xmat.copy(),
        d.xpos.copy(),
        d.xmat.copy(),
    )


def _worker_reset(qpos):
    import mujoco

    m = _W["m"]
    _W["datas"] = []
    out = []
    for qp in qpos:
        d = mujoco.MjData(m)
        d.qpos[:] = qp
        d.ctrl[:] = qp[m.jnt_qposadr[m.actuator_trnid[:, 0]]]
        _W["datas"].append(d)
        out.append(_observe(d))
    return out


def _worker_step(args):
    """Paper actions for this worker's worlds -> controller -> 20 mj_step -> observations."""
    import mujoco
    from dail_jax.sim import constants as C
    from dail_jax.sim import controller
    from dail_jax.sim import kinematics as K

    actions, closes = args
    m = _W["m"]
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    out = []
    for d, a, c in zip(_W["datas"], actions, closes):
        a = np.asarray(a, np.float64).reshape(2, 7)
        q = d.qpos[_W["arm_qadr"]].copy()
        g = K.gripper_angle_from_travel(d.qpos[_W["finger_qadr"]].mean(-1), np)
        for i, arm in enumerate(C.ARMS):
            p, r, _ = K.tcp_pose_and_jacobian(arm, q[i], np)
            rot = K.euler_to_mat(K.mat_to_euler(r, np) + a[i, 3:6], np)
            d.ctrl[_W["arm_act"][i]] = controller.solve_ik(arm, q[i], p + a[i, :3], rot, xp=np)
            grip = (
                C.GRIPPER_CLOSE_CMD_DEG
                if c[i] > 0.5
                else np.clip(g[i] + a[i, 6], 0.0, C.GRIPPER_OPEN_DEG)
            )
            d.ctrl[_W["finger_act"][i]] = K.travel_from_gripper_angle(
                np.clip(grip, 0.0, C.GRIPPER_OPEN_DEG), np
            )
        d.ctrl[:] = np.clip(d.ctrl, lo, hi)
        for _ in range(C.SUBSTEPS):
            mujoco.mj_step(m, d)
        out.append(_observe(d))
    return out


def _worker_main(conn, xml, impratio):
    """One worker process: owns its worlds' MjData for the whole run (commands over a pipe)."""
    _worker_init(xml, impratio)
    while True:
        cmd, arg = conn.recv()
        if cmd == "stop":
            break
        conn.send(_worker_reset(arg) if cmd == "reset" else _worker_step(arg))


def cpu_peer(task, infer, params, norm, qpos0, steps, workers, image_size):
    """Per-step seconds of (physics, camera, policy) for N = len(qpos0) worlds."""
    import jax
    import jax.numpy as jnp
    from dail_jax.sim import render as render_lib

    cpu = jax.devices("cpu")[0]
    m = task.env.mj_model
    cam = render_lib.Camera.create(m, task.config.gaze.camera, image_size, image_size)
    scene = render_lib.Scene.create(m)
    with jax.default_device(cpu):
        render_b = jax.jit(lambda p: render_lib.render_batch(cam, scene, p)[0])
        infer_j = jax.jit(infer)
        params_c, norm_c = jax.device_put(params, cpu), jax.device_put(norm, cpu)
    n = len(qpos0)
    parts = [p for p in np.array_split(np.arange(n), workers) if len(p)]
    ctx = mp.get_context("spawn")
    procs, conns = [], []
    for _ in parts:
        a, b = ctx.Pipe()
        pr = ctx.Process(
            target=_worker_main, args=(b, task.XML, float(task.config.impratio)), daemon=True
        )
        pr.start()
        procs.append(pr)
        conns.append(a)

    def scatter(cmd, args):
        for c, a in zip(conns, args):
            c.send((cmd, a))
        return sum((c.recv() for c in conns), [])

    try:
        obs = scatter("reset", [qpos0[p] for p in parts])

        def poses(obs):
            st = lambda k: jnp.asarray(np.stack([o[k] for o in obs]).astype(np.float32))
            return render_lib.Poses(
                geom_xpos=st(1),
                geom_xmat=st(2).reshape(n, -1, 3, 3),
                cam_xpos=st(3),
                cam_xmat=st(4).reshape(n, -1, 3, 3),
                xpos=st(5),
                xmat=st(6).reshape(n, -1, 3, 3),
            )

        def one(obs, timed):
            t0 = time.perf_counter()
            with jax.default_device(cpu):
                img = jax.block_until_ready(render_b(poses(obs)))
                t1 = time.perf_counter()
                arm = jnp.asarray(np.stack([o[0] for o in obs]))
                out = infer_j(params_c, img, arm[:, :10], arm[:, 10:], norm_c)
                act = np.asarray(out["action"])
                close = (np.asarray(out["gripper_logit"]) > 0).astype(np.float32)
            t2 = time.perf_counter()
            obs = scatter("step", [(act[p], close[p]) for p in parts])
            t3 = time.perf_counter()
            if timed is not None:
                timed += np.array([t3 - t2, t1 - t0, t2 - t1])
            return obs

        obs = one(obs, None)  # compile camera + policy, warm the workers
        timed = np.zeros(3)
        for _ in range(steps):
            obs = one(obs, timed)
    finally:
        for c in conns:
            c.send(("stop", None))
        for pr in procs:
            pr.join(timeout=10)
    return timed / steps


# ------------------------------------------------------------------------------ JAX components


def _xla_bytes(compiled) -> float:
    """XLA's plan for a compiled program: arguments + outputs + temporaries (NaN without an analysis)."""
    try:
        m = compiled.memory_analysis()
        return float(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)
    except Exception:
        return float("nan")


def _peak_bytes() -> float:
    """The first device's peak_bytes_in_use so far (NaN where the backend keeps no memory stats)."""
    import jax

    try:
        return float((jax.devices()[0].memory_stats() or {})["peak_bytes_in_use"])
    except Exception:
        return float("nan")


def _xla_flops(compiled) -> float:
    """XLA's cost analysis of a compiled program: its floating-point operations (NaN without one;
    a loop's body counted as XLA's cost analysis counts it, so compare rows, not absolute values)."""
    try:
        c = compiled.cost_analysis()
        c = c[0] if isinstance(c, (list, tuple)) else c
        return float(c["flops"])
    except Exception:
        return float("nan")


def _scan_time(fn, carry, steps, reps=2, options=None):
    """(best run s, compile s, XLA bytes, XLA flops) of ``fn`` scanned ``steps`` times."""
    import jax

    f = jax.jit(lambda c: jax.lax.scan(lambda c, _: (fn(c), None), c, None, length=steps)[0])
    t0 = time.perf_counter()
    comp = f.lower(carry).compile(options or None)
    c_s = time.perf_counter() - t0
    jax.block_until_ready(comp(carry))
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(comp(carry))
        best = min(best, time.perf_counter() - t0)
    return best, c_s, _xla_bytes(comp), _xla_flops(comp)


def _read_leaves(fn, *args) -> list[bool]:
    """Per leaf of ``args`` (flattened): does ``fn(*args)`` read it? From its jaxpr, as
    ``Evaluator.lower_finish`` finds the carry leaves the metrics read."""
    import jax
    from dail_jax.evaluation.core import _JaxprVar

    leaves, tree = jax.tree.flatten(args)
    jaxpr = jax.make_jaxpr(lambda *xs: fn(*tree.unflatten(xs)))(*leaves).jaxpr
    read = {v for e in jaxpr.eqns for v in e.invars if isinstance(v, _JaxprVar)}
    read |= {v for v in jaxpr.outvars if isinstance(v, _JaxprVar)}
    return [v in read for v in jaxpr.invars]


def _nudge(tree, mask, eps=1e-7):
    """``tree`` with ``eps`` added to its floating leaves where ``mask`` (per leaf) is set: a part
    timed alone gets new inputs each step, so XLA cannot hoist it out of the loop."""
    import jax
    import jax.numpy as jnp

    leaves, td = jax.tree.flatten(tree)
    return td.unflatten(
        [
            x + jnp.asarray(eps, x.dtype) if m and jnp.issubdtype(x.dtype, jnp.floating) else x
            for x, m in zip(leaves, mask)
        ]
    )


# The parts timed alone, in the order of the control step. A composite (physics, policy) is its
# leaves timed together; the share sums each stage of the step once (``_summed``).
PARTS = (
    "camera",
    "policy",
    "mdn",
    "crop_policy",
    "physics",
    "controller",
    "substeps",
    "detectors",
)
COMPOSITES = {"policy": ("mdn", "crop_policy"), "physics": ("controller", "substeps")}
LABELS = {
    "camera": "  camera alone",
    "policy": "  policy alone",
    "mdn": "    mdn alone",
    "crop_policy": "    crop+policy alone",
    "physics": "  physics alone",
    "controller": "    controller alone",
    "substeps": "    substeps alone",
    "detectors": "  detectors alone",
}


def parts_arg(s: str) -> list[str]:
    """--parts: comma-separated PARTS ('crop+policy' = crop_policy), 'all', or '' for none."""
    names = [x.strip().replace("+", "_") for x in s.split(",") if x.strip()]
    if names == ["all"]:
        return list(PARTS)
    bad = [x for x in names if x not in PARTS]
    if bad:
        raise argparse.ArgumentTypeError(
            f"unknown part(s) {', '.join(bad)}; valid: {', '.join(PARTS)}, all"
        )
    return [x for x in PARTS if x in names]


def _summed(timed) -> list[str]:
    """The parts whose run times the share sums: each stage of the step once, by its leaf rows
    where all of them ran, else by its composite row, else by the leaves that ran."""
    out = []
    for stage in ("camera", "policy", "physics", "detectors"):
        leaves = COMPOSITES.get(stage, ())
        if leaves and all(k in timed for k in leaves):
            out += leaves
        elif stage in timed:
            out.append(stage)
        else:
            out += [k for k in leaves if k in timed]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--sizes",
        type=_common.sizes,
        default=None,
        help="worlds N (JAX rows); default 256,1024,4096 on an accelerator, 8,16 on the CPU",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="control steps per episode (default 300; 5 on the CPU)",
    )
    p.add_argument(
        "--smoke", action="store_true", help="smoke model config (64 px images, tiny widths)"
    )
    p.add_argument(
        "--cpu-worlds",
        type=_common.sizes,
        default=[64, 256],
        help="worlds for the CPU peer ('' = skip)",
    )
    p.add_argument("--cpu-steps", type=int, default=10, help="timed control steps of the CPU peer")
    p.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="CPU peer worker processes"
    )
    p.add_argument(
        "--parts",
        type=parts_arg,
        default=list(PARTS),
        help="the parts timed alone, comma-separated: " + ", ".join(PARTS) + " (crop+policy is "
        "accepted for crop_policy; default all; '' = none)",
    )
    p.add_argument(
        "--no-components", action="store_true", help="skip the parts-alone rows (= --parts '')"
    )
    p.add_argument(
        "--no-full",
        action="store_true",
        help="skip the closed-loop rows (components and CPU peer only: a separate call under its own "
        "time limit still gives where the time goes when the full program compiles slowly)",
    )
    p.add_argument("--reps", type=int, default=2)
    p.add_argument(
        "--cache",
        action="store_true",
        help="use JAX's persistent compile cache (the CLIs' directory, "
        "README Notes): run twice to time a warm start",
    )
    p.add_argument(
        "--render-block",
        type=int,
        default=4096,
        help="camera rays per lax.map block (Evaluator block_size)",
    )
    p.add_argument(
        "--render-worlds",
        type=int,
        default=32,
        help="worlds per camera call (Evaluator render_worlds)",
    )
    p.add_argument(
        "--policy-worlds",
        type=int,
        default=None,
        help="worlds per gaze-MDN + policy call inside a step (Evaluator.policy_worlds; default "
        "core.POLICY_WORLDS; 0 = all worlds at once)",
    )
    p.add_argument(
        "--render-split",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="camera with render.Scene.split_groups (one kernel per geom type, the default) for the "
        "JAX rows; --no-render-split fuses all geom types into one kernel",
    )
    p.add_argument(
        "--render-cull",
        type=int,
        default=0,
        metavar="TILE",
        help="camera with tile culling of TILE x TILE px tiles (render.Scene.cull_tile; the same "
        "pixels) for the JAX rows; 0 (default) = the dense caster",
    )
    p.add_argument(
        "--ls-iterations",
        type=int,
        default=0,
        help="line-search steps per solver iteration (the task config's ls_iterations; 0 = the "
        "XML's 8)",
    )
    p.add_argument(
        "--xla-option",
        type=xla_option,
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help="XLA compiler option for every JAX row (repeatable), e.g. xla_gpu_autotune_level=0; "
        "given at least once, replaces core.COMPILER_OPTIONS (the evaluator's per-platform "
        "default); --xla-option none=0 compiles with no options at all",
    )
    args = p.parse_args(argv)
    if args.no_components:
        args.parts = []

    if (
        args.cache
    ):  # before JAX is imported: the CLIs' cache directory unless JAX_COMPILATION_CACHE_DIR is set
        from dail_jax.runtime import use_compile_cache

        use_compile_cache()
    import jax
    import jax.numpy as jnp

    if not args.cache:
        jax.config.update("jax_enable_compilation_cache", False)
    from dail_jax import tasks
    from dail_jax.training.config import task_config
    from dail_jax.evaluation import core, inputs
    from dail_jax.models.pipeline import make_infer
    from dail_jax.sim import render as render_lib

    cfg = task_config("pick", "smoke" if args.smoke else None)
    tcfg = tasks.default_config("pick")
    tcfg.ls_iterations = args.ls_iterations
    task = tasks.get_task("pick", tcfg)
    env = task.env
    params, norm = _common.random_model(cfg)
    S = int(cfg.dataset.image_size)
    split = render_lib.SPLIT_GROUPS if args.render_split is None else args.render_split
    infer = make_infer(cfg)
    dev = core.device_info()
    on_cpu = jax.devices()[0].platform == "cpu"
    if args.sizes is None:
        args.sizes = [8, 16] if on_cpu else [256, 1024, 4096]
    if args.steps is None:
        args.steps = 5 if on_cpu else 300
    ev = core.Evaluator(
        task,
        "model",
        model_config=cfg,
        steps=args.steps,
        block_size=args.render_block,
        render_worlds=args.render_worlds,
        render_split=split,
        render_cull=args.render_cull,
        compiler_options=None
        if args.xla_option is None
        else {k: v for k, v in args.xla_option if k != "none"},
    )
    if args.policy_worlds is not None:
        ev.policy_worlds = args.policy_worlds
    options = ev.compiler_options  # the evaluator's platform default unless --xla-option was given
    print(
        f"device: {dev['platform']} x{dev['count']} ({', '.join(dev['kinds'])}); host cores {os.cpu_count()}; "
        f"model {cfg.model.name} ({'smoke' if args.smoke else 'paper'} config, {S} px image, "
        f"{cfg.model.crop_size} px crop); {args.steps} control steps/episode; cache {'on' if args.cache else 'off'}; "
        f"camera {args.render_worlds} worlds x {args.render_block} rays per call, "
        f"geom groups {'split' if split else 'fused'}"
        f"{f', {args.render_cull} px culling tiles' if args.render_cull else ''}; policy {ev.policy_worlds or 'all'} worlds per call; "
        f"XLA options {options or 'none'}"
    )
    print()
    hdr = (
        f"{'path':<30}{'N':>6}{'compile s':>11}{'run s':>10}{'env-steps/s':>13}{'episodes/min':>14}"
        f"{'XLA MiB/w':>11}{'XLA GiB':>9}{'peak GiB':>10}{'share':>7}"
    )
    print(hdr, flush=True)
    cam, scene = ev.camera, ev.scene

    def row(name, n, compile_s, run_s, mem=np.nan, share=None, note="", bracket=False):
        ok = run_s is not None and np.isfinite(run_s)
        rate = lambda x: f"{x:,.0f}" if ok else "-"
        peak = _peak_bytes()
        print(
            f"{name:<30}{n:>6}{compile_s:>11.1f}{(f'{run_s:.2f}' if ok else 'OOM'):>10}"
            f"{rate(n * args.steps / run_s if ok else 0):>13}{rate(n * 60 / run_s if ok else 0):>14}"
            f"{mem / n / 2**20:>11.2f}{mem / 2**30:>9.2f}{(f'{peak / 2**30:.2f}' if peak == peak else '-'):>10}"
            f"{(f'({100 * share:.0f}%)' if bracket else f'{100 * share:.0f}%') if share is not None else '':>7}"
            f"{('   ' + note) if note else ''}",
            flush=True,
        )

    for n in args.sizes:
        starts, _ = inputs.random_starts(task, 0, n)
        if not args.no_full:
            t0, cpu0 = time.perf_counter(), time.process_time()
            # what ev.compile does, keeping the lowering to count its operations
            try:
                ev._compiled[n], lowered = ev.compile_with_lowering(params, norm, starts, n)
            except (
                Exception
            ) as e:  # XLA may refuse a program larger than the device at compile time
                print(
                    f"{'JAX full (' + dev['platform'] + ')':<30}{n:>6}   did not compile: {type(e).__name__}: "
                    f"{str(e).splitlines()[0][:300]}",
                    flush=True,
                )
                continue
            # process CPU time counts every thread: above the compile wall = XLA used several cores
            compile_s, compile_cpu = time.perf_counter() - t0, time.process_time() - cpu0
            mem = _xla_bytes(ev._compiled[n].loop)
            # printed before the run: a row cut by a time limit still shows its compile
            print(f"  N={n}: compiled in {compile_s:.1f} s; running", flush=True)
            try:
                out, _, timing = ev.run(params, norm, starts, chunk=n, progress=False)
                run_s = timing["run_s"]
            except Exception as e:  # e.g. RESOURCE_EXHAUSTED: the plan does not fit the device
                out, run_s = None, None
                print(f"  {type(e).__name__}: {str(e).splitlines()[0][:300]}", flush=True)
            # The full rows print before the components run, so a time limit that cuts the components
            # (three more compiles) still leaves the headline numbers.
            row(f"JAX full ({dev['platform']})", n, compile_s, run_s, mem)
            loop_text = lowered.loop.as_text()  # converted once, counted twice
            if run_s is not None:
                row("JAX full+compile", n, compile_s, compile_s + run_s, mem)
            print(
                f"  compile: {compile_s:.1f} s wall, {compile_cpu:.1f} s CPU; "
                f"{core.stablehlo_ops(loop_text):,} StableHLO ops in the loop, {core.stablehlo_ops(lowered.reset.as_text()):,} + "
                f"{core.stablehlo_ops(lowered.finish.as_text()):,} in the reset + finish ({'host CPU' if ev.ends_on_host else 'devices'}); "
                f"{core.gemm_shaped_dots(loop_text)} GEMM-shaped dots in the loop",
                flush=True,
            )
            if out is not None and out["failed"].any():
                print(f"  note: {int(out['failed'].sum())} worlds went non-finite")
            ev._compiled.pop(n, None)  # its executable's memory back before the next program
        comp = {}  # part -> (run s, compile s, XLA bytes, XLA flops)
        want = set(args.parts)
        if want:
            s0, ts0 = jax.jit(jax.vmap(task.reset_from_init))(
                jax.tree.map(jnp.asarray, starts.init), jax.random.split(jax.random.PRNGKey(0), n)
            )
            d0 = s0.data
            zero_a, zero_c = jnp.zeros((n, 14)), jnp.zeros((n, 2))
            img0 = jax.random.uniform(jax.random.PRNGKey(2), (n, S, S, 3))
            arm0 = jax.vmap(env.arm_states)(d0)
            gaze0 = jax.random.uniform(jax.random.PRNGKey(3), (n, 2), minval=0.25, maxval=0.75)
            scan = lambda fn, carry: _scan_time(fn, carry, args.steps, args.reps, options)

            def cam_step(c):
                d, acc = c
                d = d.replace(geom_xpos=d.geom_xpos + 1e-7)
                img = render_lib.render_batch(cam, scene, d, ev.block_size, ev.render_worlds)[0]
                assert img.shape[:3] == (n, S, S), img.shape
                return d, acc + img[:, 0, 0, 0].astype(jnp.float32).sum()

            # policy, mdn, crop+policy: ``infer`` (the evaluator's function) in the evaluator's
            # chunks of policy_worlds worlds (``core.map_worlds``); each row keeps only the output
            # it claims, and XLA drops the rest as dead code (the check line compares their flops).
            def image_step(key, width):  # policy: MDN -> crop -> policy; mdn: the MDN alone
                def step(c):
                    img, acc = c

                    def one(x):
                        im, a = x
                        return infer(params, im, a[:, :10], a[:, 10:], norm)[key]

                    y = core.map_worlds(one, (img, arm0), ev.policy_worlds)
                    assert y.shape == (n, width), y.shape
                    return jnp.clip(img + 1e-3 * y[:, :1, None, None], 0, 1), acc + y.sum()

                return step

            def crop_step(c):  # the crop at a given gaze + the policy: the MDN's output unused
                img, gaze, acc = c

                def one(x):
                    im, a, g = x
                    return infer(params, im, a[:, :10], a[:, 10:], norm, gaze=g)["action"]

                act = core.map_worlds(one, (img, arm0, gaze), ev.policy_worlds)
                assert act.shape == (n, 14), act.shape
                return img, jnp.clip(gaze + 1e-3 * act[:, :2], 0, 1), acc + act.sum()

            def ctl_step(d):  # the Cartesian controller (targets + DLS IK) that env.step runs first
                d = d.replace(qpos=d.qpos + 1e-7)
                ctrl = jax.vmap(env.control)(d, zero_a, zero_c)
                assert ctrl.shape == d.ctrl.shape, (ctrl.shape, d.ctrl.shape)
                return d.replace(ctrl=ctrl)

            def sub_step(c):  # what env.step runs after the controller: substeps + settle
                s, ctrl = c
                s = jax.vmap(env.physics)(s, ctrl)
                assert s.data.qpos.shape == d0.qpos.shape
                return s, ctrl

            # the env-state leaves the detectors read: the ones to nudge (a trace of task.update)
            det_reads = (
                _read_leaves(jax.vmap(task.update), s0, ts0)[: len(jax.tree.leaves(s0))]
                if "detectors" in want
                else None
            )

            def det_step(c):  # the task's per-step detectors + scoring + expert phase (_settle)
                s, ts = c
                s = _nudge(s, det_reads)
                ts1 = jax.vmap(task.update)(s, ts)
                assert jax.tree.structure(ts1) == jax.tree.structure(ts)
                return s, ts1

            # part -> (step, its initial carry); the carry built only for a part that runs
            steps_of = {
                "camera": (cam_step, lambda: (d0, jnp.zeros(()))),
                "policy": (image_step("action", 14), lambda: (img0, jnp.zeros(()))),
                "mdn": (image_step("gaze", 2), lambda: (img0, jnp.zeros(()))),
                "crop_policy": (crop_step, lambda: (img0, gaze0, jnp.zeros(()))),
                "physics": (lambda s: jax.vmap(env.step)(s, zero_a, zero_c), lambda: s0),
                "controller": (ctl_step, lambda: d0),
                "substeps": (
                    sub_step,
                    lambda: (s0, jax.jit(jax.vmap(env.control))(d0, zero_a, zero_c)),
                ),
                "detectors": (det_step, lambda: (s0, ts0)),
            }
            for k in PARTS:
                if k in want:
                    step, carry = steps_of[k]
                    comp[k] = scan(step, carry())
        summed = _summed(comp)
        tot = sum(comp[k][0] for k in summed) or np.nan
        for k, (v, c_s, mem, _) in comp.items():
            row(LABELS[k], n, c_s, v, mem, v / tot, bracket=k not in summed)
        checks = []
        for whole, leaves in COMPOSITES.items():
            if whole in comp and all(k in comp for k in leaves):
                t = sum(comp[k][0] for k in leaves)
                fl = [comp[k][3] / 1e9 for k in (*leaves, whole)]
                checks.append(
                    f"{' + '.join(LABELS[k].strip()[:-6] for k in leaves)} = {t:.3g} s vs {whole} "
                    f"{comp[whole][0]:.3g} s ({t / comp[whole][0] - 1:+.0%}); XLA GFLOP "
                    f"{' + '.join(f'{x:.3g}' for x in fl[:-1])} = {sum(fl[:-1]):.3g} vs {fl[-1]:.3g}"
                )
        for c in checks:
            print(f"  check: {c}", flush=True)
    for n in args.cpu_worlds or []:
        starts, _ = inputs.random_starts(task, 0, n)
        s0, _ = jax.jit(jax.vmap(task.reset_from_init))(
            jax.tree.map(jnp.asarray, starts.init), jax.random.split(jax.random.PRNGKey(0), n)
        )
        qpos0 = np.asarray(s0.data.qpos, np.float64)
        per = cpu_peer(task, infer, params, norm, qpos0, args.cpu_steps, min(args.workers, n), S)
        ep_s = per.sum() * args.steps
        f = per / per.sum()
        print(
            f"{'CPU MuJoCo peer (' + str(min(args.workers, n)) + ' proc)':<30}{n:>6}{'-':>11}{ep_s:>10.2f}"
            f"{n * args.steps / ep_s:>13,.0f}{n * 60 / ep_s:>14,.0f}   physics {100 * f[0]:.0f}%, camera {100 * f[1]:.0f}%, "
            f"policy {100 * f[2]:.0f}% of its step",
            flush=True,
        )
    print()
    print(
        "JAX '... alone' rows: share = of the sum of the leaf parts that ran (camera, mdn, crop+policy, "
        "controller, substeps, detectors; a composite, policy = mdn + crop+policy or physics = controller + "
        "substeps, stands in for leaves of its own that did not run); a share in brackets is not in that sum. "
        "check: the leaves' run s and XLA flops against their composite's. XLA MiB/w, XLA GiB: the loop's "
        "memory_analysis (arguments + outputs + temporaries); peak GiB: memory_stats peak_bytes_in_use so far. "
        "CPU peer: shares of its measured step time (camera + policy on the JAX CPU backend, physics in worker "
        "processes), times scaled from --cpu-steps to --steps."
    )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ValueError as e:  # EvalError (a ValueError): one line, exit 2, as the CLIs do
        core = sys.modules.get("dail_jax.evaluation.core")
        if core is None or not isinstance(e, core.EvalError):
            raise
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        sys.exit(2)
