"""What ``vmap(mjx.step)`` costs to compile with MJX's own stages and with sim/fast_mjx.py's.

    python benchmarks/fast_mjx.py                        # all four task scenes, 8 worlds
    python benchmarks/fast_mjx.py --scenes pick --batch 1024 --steps 20   # on a GPU

Per scene and implementation: StableHLO operations of the kinematics alone, of the other tree
passes fast_mjx replaces (com_pos, camlight, crb, com_vel, passive, rne) and of one batched
``mjx.step`` (what XLA compiles, ``benchmarks/evaluate.py``'s count); the cold compile of a scan of
that step (persistent cache off) and its time per step (best of ``--reps``, ``--steps`` steps in
one ``lax.scan``). The last columns are the largest pose difference after the kinematics and the
largest difference of ``qacc`` after one step (relative to its largest value): the two compute the
same quantities, up to float32 rounding.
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
from mujoco import mjx  # noqa: E402

from dail_jax.evaluation.core import stablehlo_ops  # noqa: E402
from dail_jax.sim import constants as C  # noqa: E402
from dail_jax.sim import fast_mjx as FM  # noqa: E402
from dail_jax.sim.env import Env  # noqa: E402

POSE_FIELDS = (
    "xpos",
    "xmat",
    "xanchor",
    "xaxis",
    "geom_xpos",
    "geom_xmat",
    "site_xpos",
    "site_xmat",
)
PASSES = (
    "com_pos",
    "camlight",
    "crb",
    "com_vel",
    "passive",
    "rne",
)  # in mjx.step's order, after kinematics


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    p.add_argument(
        "--scenes",
        default="pick,box_push,change_hands,knot_tying",
        help="comma-separated scene names (assets/NAME.xml)",
    )
    p.add_argument("--batch", type=int, default=8, help="worlds per step (default 8)")
    p.add_argument("--steps", type=int, default=5, help="mjx.step calls per timed scan (default 5)")
    p.add_argument("--reps", type=int, default=2, help="timed runs per row, best kept (default 2)")
    args = p.parse_args(argv)
    if args.batch < 1 or args.steps < 1 or args.reps < 1:
        p.error("--batch, --steps and --reps must be >= 1")
    scenes = _common.names(args.scenes)
    missing = [s for s in scenes if not os.path.exists(os.path.join(C.ASSETS_DIR, f"{s}.xml"))]
    if missing:
        print(
            f"error: no scene assets/{missing[0]}.xml; --scenes takes names of assets/*.xml",
            file=sys.stderr,
        )
        return 2
    jax.config.update("jax_enable_compilation_cache", False)
    dev = jax.devices()[0]
    print(
        f"device: {dev.platform} {getattr(dev, 'device_kind', '')}; batch {args.batch}; "
        f"{args.steps} steps per timed call"
    )
    print(
        f"\n{'scene':14s} {'stages':7s} {'kin ops':>8s} {'pass ops':>9s} {'step ops':>9s} {'compile s':>10s} "
        f"{'ms/step':>8s} {'max |pose diff|':>16s} {'qacc diff':>10s}"
    )
    for scene in scenes:
        env = Env(xml_path=os.path.join(C.ASSETS_DIR, f"{scene}.xml"))
        m = env.mjx_model
        d0 = env.reset(jax.random.PRNGKey(0)).data
        noise = 0.05 * jax.random.normal(jax.random.PRNGKey(1), (args.batch, m.nq))
        d = jax.vmap(lambda q: d0.replace(qpos=q))(d0.qpos + noise)
        ready = jax.jit(jax.vmap(lambda x: mjx.forward(m, x)))(d)  # every field the passes read
        poses, stepped = {}, {}
        for name, stage in (("mjx", FM._MJX.get), ("fast", lambda n: getattr(FM, n))):
            step = mjx.step if name == "mjx" else FM.step
            kin_ops = stablehlo_ops(
                jax.jit(jax.vmap(lambda x: stage("kinematics")(m, x))).lower(d).as_text()
            )
            pass_ops = sum(
                stablehlo_ops(
                    jax.jit(jax.vmap(lambda x, p=p: stage(p)(m, x))).lower(ready).as_text()
                )
                for p in PASSES
            )
            poses[name] = jax.jit(jax.vmap(lambda x: stage("kinematics")(m, x)))(d)
            stepped[name] = jax.jit(jax.vmap(lambda x: step(m, x)))(d).qacc
            scan = jax.jit(
                lambda x: jax.lax.scan(
                    lambda c, _: (jax.vmap(lambda y: step(m, y))(c), None),
                    x,
                    None,
                    length=args.steps,
                )[0]
            )
            lowered = scan.lower(d)
            t0 = time.perf_counter()
            compiled = lowered.compile()
            compile_s = time.perf_counter() - t0
            step_ops = stablehlo_ops(jax.jit(jax.vmap(lambda x: step(m, x))).lower(d).as_text())
            best = float("inf")
            for _ in range(args.reps):
                t0 = time.perf_counter()
                jax.block_until_ready(compiled(d))
                best = min(best, time.perf_counter() - t0)
            diff = qacc = ""
            if name == "fast":
                diff = f"{max(float(jnp.max(jnp.abs(getattr(poses['mjx'], f) - getattr(poses['fast'], f)))) for f in POSE_FIELDS):.1e}"
                qacc = f"{float(jnp.max(jnp.abs(stepped['mjx'] - stepped['fast'])) / jnp.max(jnp.abs(stepped['mjx']))):.1e}"
            print(
                f"{scene:14s} {name:7s} {kin_ops:8,d} {pass_ops:9,d} {step_ops:9,d} {compile_s:10.1f} "
                f"{1e3 * best / args.steps:8.2f} {diff:>16s} {qacc:>10s}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
