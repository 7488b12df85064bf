"""`make run`: the reproduce pipeline's smoke scale for Pick, end to end, on the CPU.

    python -m experiments.run_default [--out out/reproduce_smoke] [--video 1]
    python -m experiments.run_default --rollout [--worlds 8] [--steps 50] [--res 128]   # physics only

Default: first the shipped CPU-scale Transformer (assets/pretrained/pick_cpu_transformer, made by
``python -m experiments.reproduce --scale cpu`` + ``experiments.make_pretrained``) closed loop on 32
fresh positions -> out/pretrained_pick/ (success table, videos, learning curve); then
``python -m experiments.reproduce --scale smoke --tasks pick --video K`` —
scripted-expert demos -> 6 tiny trainings (transformer, baseline, baseline_gap x seeds 0, 1)
-> closed-loop evaluation of all six in batched MJX worlds (MP4s of the first K episodes)
-> attention rollout -> RESULTS.md; then prints where the outputs are. A second call skips
every stage whose outputs exist (delete OUT to start again).

``--rollout``: the scripted two-arm pick alone (dail_jax.sim.demo) in a batch of worlds,
printing compile time and physics throughput, world 0 rendered to out/pick_rollout.mp4.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PRETRAINED = os.path.join(ROOT, "assets", "pretrained", "pick_cpu_transformer")
LOOK_AT = (
    (
        "RESULTS.md",
        "the report: claims and verdicts, success tables with 95% CIs, paired differences",
    ),
    ("RESULTS_figures/pick_success.png", "success rate per subtask of the six models"),
    (
        "eval/pick/all/videos/",
        "one MP4 per model: its first evaluation episode, head_left camera, red ring = predicted gaze",
    ),
    (
        "attention/pick_s0/attention_time_series.png",
        "attention to left arm / right arm / image over the episode",
    ),
    ("data/pick.h5", "the demonstrations (python -m experiments.dataset_info OUT/data/pick.h5)"),
    ("runs/pick/", "training runs (checkpoints, TensorBoard logs)"),
)


def rollout(args) -> int:
    """The scripted pick in a batch of MJX worlds -> throughput numbers + an MP4 of world 0."""
    import imageio.v2 as imageio
    import jax
    import numpy as np

    from dail_jax import io
    from dail_jax.sim import constants as C
    from dail_jax.sim import demo
    from dail_jax.sim.env import Env

    env = Env(arm_q_noise=0.02, object_xy_noise=0.02)
    keys = jax.random.split(jax.random.PRNGKey(0), args.worlds)
    s0 = jax.jit(jax.vmap(env.reset))(keys)
    targets = demo.fruit_lift_targets(*demo.object_xy_z(env, np.asarray(s0.data.qpos)), args.steps)
    print(
        f"Pick scene, {args.worlds} worlds x {args.steps} control steps x {env.config.substeps} substeps "
        f"on {jax.devices()[0].platform}"
    )
    fn = demo.make_pick_rollout(env, args.worlds, args.steps)
    t0 = time.perf_counter()
    compiled = fn.lower(s0, *targets).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    s, qpos = compiled(s0, *targets)
    jax.block_until_ready(qpos)
    t_run = time.perf_counter() - t0
    n_phys = args.worlds * args.steps * env.config.substeps
    print(
        f"compile {t_compile:.1f} s (persistent cache: {'on' if jax.config.jax_compilation_cache_dir else 'off'}); "
        f"rollout {t_run:.2f} s = {n_phys / t_run:,.0f} physics steps/s, "
        f"{args.worlds * args.steps / t_run:,.0f} control steps/s"
    )
    q = np.asarray(qpos)
    lifted = [
        (q[:, -1, a + 2] - q[:, 0, a + 2] > 0.5 * demo.LIFT).mean() for a in env.object_qadr[:2]
    ]
    print(
        f"failed worlds: {int(np.asarray(s.failed).sum())}/{args.worlds}; fruit lifted: "
        + ", ".join(f"{n} {100 * f:.0f}%" for n, f in zip(env.object_names, lifted))
    )
    t0 = time.perf_counter()
    frames = np.asarray(demo.render_qpos_frames(env, qpos[0], args.res, args.res))
    print(
        f"rendered {len(frames)} frames {args.res}x{args.res} of world 0 in {time.perf_counter() - t0:.1f} s "
        "(incl. compile)"
    )
    out = args.mp4
    with io.atomic_file(out) as tmp:
        imageio.mimwrite(tmp, list(frames), fps=int(round(1 / C.CONTROL_DT)), macro_block_size=1)
    print(f"wrote {out} ({len(frames)} frames)")
    return 0


def pretrained(args) -> int:
    """The shipped CPU-scale Transformer closed loop on fresh positions: success table, videos
    with the gaze ring, and the learning curve of the run that made it. A clean subprocess, so it
    compiles with the default XLA options (the smoke pipeline below sets fast-compile flags)."""
    if not os.path.isdir(PRETRAINED):
        print(f"(no shipped checkpoint at {PRETRAINED}; skipping its evaluation)")
        return 0
    out = args.pretrained_out
    if os.path.isfile(os.path.join(out, "results.json")):
        print(f"shipped checkpoint already evaluated: {out}/summary.md (delete {out} to rerun)")
    else:
        cmd = [
            sys.executable,
            "-m",
            "experiments.evaluate",
            "--checkpoint",
            PRETRAINED,
            "--task",
            "pick",
            "--initial-positions",
            "random",
            "--seed",
            "1000",
            "--num-episodes",
            str(args.pretrained_episodes),
            "--video",
            str(max(args.video, 2)),
            "--out",
            out,
        ] + (["--no-progress"] if args.no_progress else [])
        print("python -m " + " ".join(cmd[2:]))
        env = dict(os.environ)
        env.pop("XLA_FLAGS", None)
        rc = subprocess.call(cmd, env=env)
        if rc != 0:
            return rc
    with open(os.path.join(PRETRAINED, "pretrained.json")) as f:
        meta = json.load(f)
    if meta.get("learning_curve"):
        from dail_jax.evaluation.curve import plot_curve

        plot_curve(
            os.path.join(out, "learning_curve.png"),
            meta["learning_curve"],
            label="shipped transformer",
        )
    print(f"\nShipped Transformer ({PRETRAINED}, trained by: {meta.get('command', '?')}):")
    print(
        f"  {out}/summary.md               success per subtask with 95% CIs on {args.pretrained_episodes} fresh positions"
    )
    print(f"  {out}/videos/                  head camera, red ring = the predicted gaze")
    print(
        f"  {out}/learning_curve.png       closed-loop success vs training step of the run that made it\n"
    )
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.run_default",
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--out", default=os.path.join("out", "reproduce_smoke"), help="pipeline work directory"
    )
    p.add_argument(
        "--video", type=int, default=1, metavar="K", help="evaluation MP4s per model (default 1)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars (logs, CI)")
    p.add_argument(
        "--pretrained-out",
        default=os.path.join("out", "pretrained_pick"),
        help="where the shipped checkpoint's evaluation goes",
    )
    p.add_argument(
        "--pretrained-episodes",
        type=int,
        default=32,
        help="fresh positions for the shipped checkpoint",
    )
    p.add_argument(
        "--rollout", action="store_true", help="only the scripted physics rollout (no learning)"
    )
    p.add_argument("--worlds", type=int, default=8, help="--rollout: parallel worlds")
    p.add_argument("--steps", type=int, default=50, help="--rollout: 10 Hz control steps per world")
    p.add_argument("--res", type=int, default=128, help="--rollout: video resolution (square)")
    p.add_argument(
        "--mp4", default=os.path.join("out", "pick_rollout.mp4"), help="--rollout: MP4 path"
    )
    args = p.parse_args(argv)
    if args.rollout:
        if args.worlds < 1 or args.steps < 10 or args.res < 16:
            print("error: need --worlds >= 1, --steps >= 10, --res >= 16", file=sys.stderr)
            return 2
        if not args.mp4.endswith(".mp4"):
            print(f"error: --mp4 must end in .mp4, got {args.mp4!r}", file=sys.stderr)
            return 2
        return rollout(args)
    rc = pretrained(args)
    if rc != 0:
        return rc
    from dail_jax.reproduce import pipeline as reproduce

    cmd = ["--scale", "smoke", "--tasks", "pick", "--out", args.out, "--video", str(args.video)]
    cmd += ["--no-progress"] if args.no_progress else []
    print("python -m experiments.reproduce " + " ".join(cmd))
    rc = reproduce.main(cmd)
    if rc == 0:
        print("\nWhat to look at (under " + args.out + "):")
        for path, what in LOOK_AT:
            print(f"  {path:45s} {what}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
