"""`make run` for now: a batched, jitted rollout of the Pick scene -> throughput numbers + an MP4.

    python -m experiments.run_default [--worlds 8] [--steps 50] [--res 128] [--out out/pick_rollout.mp4]

Every world runs the scripted two-arm fruit pick (dail_jax.sim.demo) from its
own randomised start; world 0 is rendered from head_left with the pure-JAX
camera and written as an MP4 (10 fps = real time).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--worlds", type=int, default=8, help="parallel worlds (vmap batch; CPU first calls at 32 did not finish on the shared 2-core machine, see docs/SIM.md)")
  p.add_argument("--steps", type=int, default=50, help="10 Hz control steps per world")
  p.add_argument("--res", type=int, default=128, help="video resolution (square)")
  p.add_argument("--out", default=os.path.join("out", "pick_rollout.mp4"), help="MP4 path")
  args = p.parse_args(argv)
  if args.worlds < 1 or args.steps < 10 or args.res < 16:
    print("error: need --worlds >= 1, --steps >= 10, --res >= 16", file=sys.stderr)
    return 2
  if not args.out.endswith(".mp4"):
    print(f"error: --out must end in .mp4, got {args.out!r}", file=sys.stderr)
    return 2

  import imageio.v2 as imageio
  import jax
  import numpy as np

  from dail_jax.sim import constants as C
  from dail_jax.sim import demo
  from dail_jax.sim.env import Env

  env = Env(arm_q_noise=0.02, object_xy_noise=0.02)
  keys = jax.random.split(jax.random.PRNGKey(0), args.worlds)
  s0 = jax.jit(jax.vmap(env.reset))(keys)
  targets = demo.fruit_lift_targets(*demo.object_xy_z(env, np.asarray(s0.data.qpos)), args.steps)
  print(f"Pick scene, {args.worlds} worlds x {args.steps} control steps x {env.config.substeps} substeps "
        f"on {jax.devices()[0].platform}")
  fn = demo.make_pick_rollout(env, args.worlds, args.steps)
  t0 = time.perf_counter()
  compiled = fn.lower(s0, *targets).compile()
  t_compile = time.perf_counter() - t0
  t0 = time.perf_counter()
  s, qpos = compiled(s0, *targets)
  jax.block_until_ready(qpos)
  t_run = time.perf_counter() - t0
  n_phys = args.worlds * args.steps * env.config.substeps
  print(f"compile {t_compile:.1f} s (persistent cache: {'on' if jax.config.jax_compilation_cache_dir else 'off'}); "
        f"rollout {t_run:.2f} s = {n_phys / t_run:,.0f} physics steps/s, "
        f"{args.worlds * args.steps / t_run:,.0f} control steps/s")
  q = np.asarray(qpos)
  lifted = [(q[:, -1, a + 2] - q[:, 0, a + 2] > 0.5 * demo.LIFT).mean() for a in env.object_qadr[:2]]
  print(f"failed worlds: {int(np.asarray(s.failed).sum())}/{args.worlds}; fruit lifted: "
        + ", ".join(f"{n} {100 * f:.0f}%" for n, f in zip(env.object_names, lifted)))

  t0 = time.perf_counter()
  frames = np.asarray(demo.render_qpos_frames(env, qpos[0], args.res, args.res))
  print(f"rendered {len(frames)} frames {args.res}x{args.res} of world 0 in {time.perf_counter() - t0:.1f} s "
        "(incl. compile)")
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  tmp = args.out[:-4] + ".tmp.mp4"
  imageio.mimwrite(tmp, list(frames), fps=int(round(1 / C.CONTROL_DT)), macro_block_size=1)
  os.replace(tmp, args.out)
  print(f"wrote {args.out} ({len(frames)} frames)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
