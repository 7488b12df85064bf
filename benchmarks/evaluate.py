"""Closed-loop evaluation throughput and memory: Pick with the Transformer, vs a CPU MuJoCo peer.

    python benchmarks/evaluate.py --cpu-worlds 256 --workers 16    # accelerator: paper config (256 px), N = 256, 1024, 4096, 300 steps
    python benchmarks/evaluate.py --sizes 8,16 --cpu-worlds ''     # CPU: the defaults there are N = 8, 16 and 5 steps
    python benchmarks/evaluate.py --smoke --sizes 4,16 --steps 5 --cpu-worlds 4,16 --cpu-steps 3   # 64 px smoke widths

JAX rows (the device JAX picks; random-init params: throughput does not depend on the weights):
  full      ``evaluation.core.Evaluator`` with policy 'model': render head_left -> gaze MDN ->
            foveate -> Transformer -> Cartesian controller -> physics -> detectors, one jitted
            lax.scan over ``--steps`` control steps, N worlds in one chunk.
  physics   the same scan with only ``vmap(env.step)`` (IK + 20 MJX substeps), zero actions.
  camera    the same scan with only ``render_batch`` of head_left, in the evaluator's chunks of
            worlds (poses nudged per step so the render cannot be hoisted out of the loop).
  policy    the same scan with only ``make_infer`` on N images (nudged per step likewise), in the
            evaluator's chunks of ``policy_worlds`` worlds (``core.map_worlds``).
One table, one row per (path, N): compile s (lower + XLA compile; persistent cache OFF unless
--cache, so the cold number), run s (one batch of N episodes of --steps steps, best of --reps
for the parts), env-steps/s = N * steps / run s, episodes/min, "XLA MiB/w" = the compiled loop's
memory_analysis() (arguments + outputs + temporaries, what ``Evaluator.choose_chunk`` plans with)
per world, "XLA GiB" the same in all, "peak GiB" = the device's ``memory_stats()``
peak_bytes_in_use after the row (the process's peak so far, so rows run in increasing N; "-"
where the backend has no memory stats, e.g. the CPU), "share" = the part's run time as a share of
the three parts' sum. A program that does not fit the device prints its XLA plan and "OOM".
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

import _common  # noqa: F401  first: the checkout on sys.path, XLA's flags before JAX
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


def _scan_time(fn, carry, steps, reps=2, options=None):
    """(best run s, compile s, XLA bytes) of ``fn`` scanned ``steps`` times."""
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
    return best, c_s, _xla_bytes(comp)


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
        "--no-components", action="store_true", help="skip the physics/camera/policy-alone rows"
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
    from dail_jax.training.config import load_config
    from dail_jax.evaluation import core, inputs
    from dail_jax.models import get_model
    from dail_jax.models.pipeline import make_infer
    from dail_jax.sim import render as render_lib

    cfg = load_config(
        os.path.join(
            _common.ROOT, "experiments", "configs", "pick.py" + (":smoke" if args.smoke else "")
        )
    )
    task = tasks.get_task("pick")
    env = task.env
    params = {
        "gaze": get_model("gaze_mdn", cfg).init(jax.random.PRNGKey(0)),
        "policy": get_model(cfg.model.name, cfg).init(jax.random.PRNGKey(1)),
    }
    norm = {
        "state_mean": np.zeros(22, np.float32),
        "state_std": np.ones(22, np.float32),
        "action_mean": np.zeros(14, np.float32),
        "action_std": np.full(14, 0.01, np.float32),
    }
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
        f"geom groups {'split' if split else 'fused'}; policy {ev.policy_worlds or 'all'} worlds per call; "
        f"XLA options {options or 'none'}"
    )
    print()
    hdr = (
        f"{'path':<30}{'N':>6}{'compile s':>11}{'run s':>10}{'env-steps/s':>13}{'episodes/min':>14}"
        f"{'XLA MiB/w':>11}{'XLA GiB':>9}{'peak GiB':>10}{'share':>7}"
    )
    print(hdr, flush=True)
    cam, scene = ev.camera, ev.scene

    def row(name, n, compile_s, run_s, mem=np.nan, share=None, note=""):
        ok = run_s is not None and np.isfinite(run_s)
        rate = lambda x: f"{x:,.0f}" if ok else "-"
        peak = _peak_bytes()
        print(
            f"{name:<30}{n:>6}{compile_s:>11.1f}{(f'{run_s:.2f}' if ok else 'OOM'):>10}"
            f"{rate(n * args.steps / run_s if ok else 0):>13}{rate(n * 60 / run_s if ok else 0):>14}"
            f"{mem / n / 2**20:>11.2f}{mem / 2**30:>9.2f}{(f'{peak / 2**30:.2f}' if peak == peak else '-'):>10}"
            f"{(f'{100 * share:.0f}%' if share is not None else ''):>7}{('   ' + note) if note else ''}",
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
        comp = {}  # part -> (run s, compile s, XLA bytes)
        if not args.no_components:
            s0, _ = jax.jit(jax.vmap(task.reset_from_init))(
                jax.tree.map(jnp.asarray, starts.init), jax.random.split(jax.random.PRNGKey(0), n)
            )
            zero_a, zero_c = jnp.zeros((n, 14)), jnp.zeros((n, 2))
            comp["physics"] = _scan_time(
                lambda s: jax.vmap(env.step)(s, zero_a, zero_c), s0, args.steps, args.reps, options
            )
            d0 = s0.data

            def cam_step(c):
                d, acc = c
                d = d.replace(geom_xpos=d.geom_xpos + 1e-7)
                img = render_lib.render_batch(cam, scene, d, ev.block_size, ev.render_worlds)[0]
                return d, acc + img[:, 0, 0, 0].astype(jnp.float32).sum()

            comp["camera"] = _scan_time(
                cam_step, (d0, jnp.zeros(())), args.steps, args.reps, options
            )
            img0 = jax.random.uniform(jax.random.PRNGKey(2), (n, S, S, 3))
            arm0 = jax.vmap(env.arm_states)(d0)

            def pol_step(c):
                img, acc = c

                def one(x):
                    im, a = x
                    return infer(params, im, a[:, :10], a[:, 10:], norm)["action"]

                act = core.map_worlds(
                    one, (img, arm0), ev.policy_worlds
                )  # as the evaluator calls it
                return jnp.clip(img + 1e-3 * act[:, :1, None, None], 0, 1), acc + act.sum()

            comp["policy"] = _scan_time(
                pol_step, (img0, jnp.zeros(())), args.steps, args.reps, options
            )
        tot = sum(v[0] for v in comp.values()) or np.nan
        for k, (v, c_s, mem) in comp.items():
            row(f"  {k} alone", n, c_s, v, mem, v / tot)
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
        "JAX '... alone' rows: share = of the sum of the three parts timed alone. XLA MiB/w, XLA GiB: the loop's "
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
