"""Physics steps/s of the MJX Pick scene vs batch size, compile time, and the plain CPU MuJoCo peer.

    python benchmarks/sim.py                         # batches 1..4096, all cores for CPU MuJoCo
    python benchmarks/sim.py --batch 1,8,32,128 --control-steps 2 --cpu-worlds 64   # 2-core CPU, minutes

MJX rows time ``jit(vmap(env.physics))`` (one 10 Hz control step = SUBSTEPS
``mjx.step`` calls in a ``lax.scan``, ctrl held at the home pose) and, with
``--with-controller``, the full ``env.step`` (IK + physics). physics steps/s =
batch * control steps * SUBSTEPS / wall time: simulated substeps. Since 5c795cb ``Env.substeps``
makes SUBSTEPS + 1 ``mjx.step`` calls per control step (the last only derives the final poses,
docs/SIM.md), so older rows did 1/20 less work for the same count. Compile time is the first
``lower().compile()`` per batch size with JAX's persistent cache switched OFF,
so it is the cold number. The CPU MuJoCo row steps the same scene from the
same start (one MjData per thread, ``mujoco.rollout`` over all cores).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import _common  # noqa: F401  first: the checkout on sys.path, XLA's flags before JAX
# isort: split

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import rollout  # noqa: E402

from dail_jax.sim import constants as C  # noqa: E402
from dail_jax.sim import mujoco_cpu  # noqa: E402
from dail_jax.sim.env import Env  # noqa: E402


def bench_mjx(env: Env, batch: int, control_steps: int, with_controller: bool, reps: int):
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    s0 = jax.jit(jax.vmap(env.reset))(keys)
    jax.block_until_ready(s0)
    if with_controller:
        act = jnp.zeros((batch, 14), jnp.float32)
        close = jnp.zeros((batch, 2), jnp.float32)
        one = lambda s: env.step(s, act[0], close[0])
    else:
        one = lambda s: env.physics(s, s.data.ctrl)

    def many(s):
        return jax.lax.fori_loop(0, control_steps, lambda i, s: one(s), s)

    t0 = time.perf_counter()
    fn = jax.jit(jax.vmap(many)).lower(s0).compile()
    compile_s = time.perf_counter() - t0
    s = fn(s0)  # warm-up
    jax.block_until_ready(s)
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        s = fn(s)
        jax.block_until_ready(s)
        best = min(best, time.perf_counter() - t0)
    ok = bool(jnp.all(jnp.isfinite(s.data.qpos))) and not bool(jnp.any(s.failed))
    return compile_s, batch * control_steps * env.config.substeps / best, ok


def bench_cpu(m: mujoco.MjModel, worlds: int, nstep: int, threads: int):
    d0 = mujoco_cpu.home_data(m)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d0, state0, spec)
    init = np.tile(state0, (worlds, 1))
    ctrl = np.tile(d0.ctrl, (worlds, nstep, 1))
    datas = [mujoco.MjData(m) for _ in range(threads)]
    rollout.rollout(m, datas, init[:1], ctrl[:1, :2])  # warm-up (thread pool, allocation)
    t0 = time.perf_counter()
    st, _ = rollout.rollout(m, datas, init, ctrl)
    dt = time.perf_counter() - t0
    return worlds * nstep / dt, bool(np.all(np.isfinite(st)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--xml", default=C.PICK_XML, help="scene XML (default: assets/pick.xml)")
    p.add_argument(
        "--batch",
        type=lambda s: _common.ints(s, minimum=1, nonempty=True),
        default=[1, 8, 32, 128, 512, 1024, 4096],
        help="MJX batch sizes",
    )
    p.add_argument(
        "--control-steps", type=int, default=5, help="10 Hz control steps per timed call"
    )
    p.add_argument(
        "--reps", type=int, default=3, help="timed calls per batch size (best is reported)"
    )
    p.add_argument(
        "--with-controller",
        action="store_true",
        help="time env.step (IK + physics) instead of physics only",
    )
    p.add_argument(
        "--solver", choices=["", "newton", "cg"], default="", help="override the XML solver"
    )
    p.add_argument("--iterations", type=int, default=0, help="override solver iterations (0 = XML)")
    p.add_argument(
        "--ls-iterations", type=int, default=0, help="override line-search iterations (0 = XML)"
    )
    p.add_argument(
        "--cpu-worlds", type=int, default=1024, help="worlds for the CPU MuJoCo peer (0 = skip)"
    )
    p.add_argument(
        "--cpu-steps", type=int, default=200, help="physics steps per world for CPU MuJoCo"
    )
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="CPU MuJoCo threads")
    p.add_argument(
        "--cache",
        action="store_true",
        help="keep JAX's persistent compile cache on (compile times then warm)",
    )
    args = p.parse_args(argv)
    if not os.path.exists(args.xml):
        print(
            f"error: scene {args.xml!r} not found; pass --xml PATH to an MJCF file", file=sys.stderr
        )
        return 2
    if not args.cache:
        jax.config.update("jax_enable_compilation_cache", False)

    env = Env(
        xml_path=args.xml,
        solver=args.solver,
        iterations=args.iterations,
        ls_iterations=args.ls_iterations,
    )
    m = env.mj_model
    dev = jax.devices()[0]
    print(
        f"scene {os.path.relpath(args.xml)}: nq={m.nq} nv={m.nv} nu={m.nu} ngeom={m.ngeom}; "
        f"solver={['pgs', 'cg', 'newton'][m.opt.solver]} iterations={m.opt.iterations} "
        f"ls_iterations={m.opt.ls_iterations} dt={m.opt.timestep} substeps={env.config.substeps}"
    )
    print(
        f"JAX device: {dev.platform} {dev.device_kind}; host cores: {os.cpu_count()}; "
        f"timed: {'env.step (IK + physics)' if args.with_controller else 'env.physics'}"
    )
    print()
    print(f"{'engine':<24}{'batch':>7}{'compile s':>11}{'physics steps/s':>18}{'ok':>5}")
    for b in args.batch:
        c, sps, ok = bench_mjx(env, b, args.control_steps, args.with_controller, args.reps)
        print(
            f"{'MJX (JAX, ' + dev.platform + ')':<24}{b:>7}{c:>11.1f}{sps:>18,.0f}{'yes' if ok else 'NO':>5}",
            flush=True,
        )
    if args.cpu_worlds:
        sps, ok = bench_cpu(m, args.cpu_worlds, args.cpu_steps, args.threads)
        name = f"CPU MuJoCo ({args.threads} thr)"
        print(f"{name:<24}{args.cpu_worlds:>7}{'-':>11}{sps:>18,.0f}{'yes' if ok else 'NO':>5}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
