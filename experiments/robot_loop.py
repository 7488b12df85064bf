"""Run an exported policy in the 10 Hz control loop against the CPU MuJoCo stand-in robot.

    python -m experiments.robot_loop --artifact exports/pick_transformer --task pick
    python -m experiments.robot_loop --artifact exports/pick_transformer --task pick --steps 50 --no-realtime

Prints timing statistics (mean, p50, p99, max of Policy.act, robot I/O and the whole
cycle; missed deadlines). The stand-in (dail_jax.sim.standin_robot) implements the
dail_jax.deploy.robot.Robot protocol; a real driver implements the same four methods.
A bad argument or artifact (an edited byte, another format version) prints one line and exits
2, and so does a --task other than the artifact's, unless --force.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    from dail_jax.runtime import guard

    return guard(_main, argv)  # a bad argument, artifact or path: one line, exit 2


def _main(argv) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.robot_loop", description=__doc__.splitlines()[0]
    )
    p.add_argument("--artifact", required=True, help="directory written by experiments.export")
    p.add_argument(
        "--task", default=None, help="task (scene + rules); default: the artifact's task"
    )
    p.add_argument(
        "--force", action="store_true", help="run the artifact on a --task it was not exported for"
    )
    p.add_argument(
        "--scene",
        default=None,
        help="scene XML (default: the task's scene from dail_jax.sim.constants)",
    )
    p.add_argument("--steps", type=int, default=100, help="control cycles (default 100 = 10 s)")
    p.add_argument(
        "--realtime",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="sleep to hold 10 Hz (default) or run as fast as possible (--no-realtime)",
    )
    p.add_argument(
        "--release-rule",
        default="auto",
        choices=("auto", "on", "off"),
        help="KnotTying release rule (auto: on for task knot_tying)",
    )
    p.add_argument(
        "--object-noise", type=float, default=0.0, help="uniform xy jitter (m) of the objects"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--onnx-threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--json", action="store_true", help="also print the statistics as JSON")
    args = p.parse_args(argv)
    if args.steps < 1:
        print("error: --steps must be >= 1", file=sys.stderr)
        return 2

    from dail_jax.deploy.runtime import ArtifactError, Policy, check_task, describe, read_metadata
    from dail_jax.deploy.robot import run_loop

    try:
        meta = read_metadata(args.artifact)  # format, version, every byte of the metadata
        task = args.task or meta.get("task")
        check_task(meta, task, args.force, where=f"artifact {args.artifact}")
        from dail_jax.sim.standin_robot import StandInRobot, scene_for_task

        scene = args.scene or scene_for_task(task)
        rule = {"on": True, "off": False}.get(args.release_rule)  # None: auto, from the task
        if rule is None and args.task is not None:
            rule = args.task == "knot_tying"
        policy = Policy.load(
            args.artifact,
            onnx_threads=args.onnx_threads,
            release_rule=rule,
            task=task,
            force_task=args.force,
        )
    except (ArtifactError, ValueError) as e:
        print(f"error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    print(describe(policy.metadata))
    if task != policy.task:
        print(
            f"warning: artifact was exported for {policy.task!r}, running it on {task!r} (--force)",
            file=sys.stderr,
        )
    h, w, _ = policy.image_shape
    robot = StandInRobot(
        scene, image_size=(h, w), object_xy_noise=args.object_noise, seed=args.seed
    )
    print(
        f"stand-in robot: {scene}, {w}x{h} head_left from the JAX camera; release rule "
        f"{'on' if policy.release is not None else 'off'}"
    )
    stats = run_loop(policy, robot, args.steps, realtime=args.realtime, progress=True)
    print(stats.table())
    sim = robot.timing_summary()
    print(
        "stand-in I/O breakdown (ms): "
        + ", ".join(f"{k} mean {v['mean']:.2f} p99 {v['p99']:.2f}" for k, v in sim.items())
    )
    if stats.released_at:
        print(f"release rule fired at step {stats.released_at[0]}")
    if args.json:
        print(
            json.dumps(
                {"loop": stats.summary(), "policy": policy.timing_stats(), "standin": sim}, indent=2
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
