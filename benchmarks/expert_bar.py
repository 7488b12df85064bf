"""Per-subtask success of a task's scripted expert over sampled initial positions (physics only).

    python benchmarks/expert_bar.py --task pick --num 1000              # the bar: >= 95% per subtask
    python benchmarks/expert_bar.py --task box_push --num 128 --batch-size 64   # 2-core CPU: a few minutes
    python benchmarks/expert_bar.py --task pick --num 256 --noise-prob 0.05     # with the demo noise
    python benchmarks/expert_bar.py --task knot_tying --num 32 --batch-size 16 \
        --set init_subtask=pull_out --set last_subtask=pull_out                 # one KnotTying subtask

Initial positions come from the task's sampler with the same per-episode seeds
as generate_demos (seed 0 = the demo seeds). The subtask detectors are the
task's (the ones that later score learned policies). Prints one table: per
subtask successes / n, rate with a 95% Wilson interval, mean first step; then
episode-end metrics (mean, max); compile time and episodes/s. Exit code 1 if a
subtask is below --bar. On CPU keep --batch-size <= 64 (128 hung in the first
call on the 2-core machine).
"""

from __future__ import annotations

import argparse
import ast
import sys
import time

import _common  # noqa: F401  first: the checkout on sys.path, XLA's flags before JAX
# isort: split

import jax  # noqa: E402
import numpy as np  # noqa: E402

from dail_jax import tasks  # noqa: E402
from dail_jax.evaluation.stats import wilson_interval  # noqa: E402
from dail_jax.tasks import rollout  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--task", required=True, help=", ".join(tasks.task_names()))
    p.add_argument("--num", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--noise-prob",
        type=float,
        default=0.0,
        help="injected perturbations (default 0: clean expert)",
    )
    p.add_argument("--bar", type=float, default=0.95)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a task config field, dotted for nested ones (idle.scale=0)",
    )
    args = p.parse_args(argv)
    if args.task not in tasks.task_names():
        print(
            f"error: unknown task '{args.task}'; choose one of {', '.join(tasks.task_names())}",
            file=sys.stderr,
        )
        return 2
    if args.num < 1 or args.batch_size < 1:
        print("error: --num and --batch-size must be >= 1", file=sys.stderr)
        return 2
    cfg = tasks.default_config(args.task)
    for kv in args.set:
        k, sep, v = kv.partition("=")
        *path, leaf = k.split(".")
        node = cfg
        for part in path:
            node = node.get(part) if isinstance(node, type(cfg)) else None
        if (
            not sep
            or not isinstance(node, type(cfg))
            or leaf not in node
            or isinstance(node[leaf], type(cfg))
        ):
            print(
                f"error: --set expects KEY=VALUE with KEY a {args.task} config field (dotted for nested: "
                f"idle.scale), got '{kv}'",
                file=sys.stderr,
            )
            return 2
        try:
            val = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            val = v  # a bare string such as pull_out
        try:
            node[leaf] = val
        except TypeError as e:
            print(f"error: --set {kv}: {str(e).splitlines()[0]}", file=sys.stderr)
            return 2
    try:
        task = tasks.get_task(args.task, cfg)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    noise = rollout.default_noise_config()
    noise.prob = args.noise_prob
    r = rollout.Rollout(task, image_size=None, noise=noise)
    B = args.batch_size
    t0 = time.time()
    fn = r._fn.lower(rollout.episode_keys(rollout.episode_seeds(args.seed, 0, B))).compile()
    t_compile = time.time() - t0
    succ, first, mets, failed = [], [], [], 0
    t0 = time.time()
    done = 0
    from tqdm import tqdm

    with tqdm(total=args.num, desc=f"{args.task} expert", unit="ep") as bar:
        while done < args.num:
            out = jax.tree.map(
                np.asarray,
                jax.device_get(fn(rollout.episode_keys(rollout.episode_seeds(args.seed, done, B)))),
            )
            k = min(B, args.num - done)
            succ.append(out["success"][:k])
            first.append(out["first_step"][:k])
            mets.append({n: v[:k] for n, v in out["metrics"].items()})
            failed += int(out["failed"][:k].sum())
            done += k
            bar.update(k)
    t_run = time.time() - t0
    succ = np.concatenate(succ)
    first = np.concatenate(first)
    n = len(succ)
    dev = jax.devices()[0]
    print(
        f"\n{args.task}: expert over {n} sampled initial positions (seed {args.seed}, noise prob {args.noise_prob}), "
        f"device {dev.platform}:{dev.device_kind}, batch {B}, {r.steps} control steps"
    )
    print(f"{'subtask':<16}{'success':>10}{'rate':>8}{'95% CI':>18}{'mean first step':>17}")
    ok = True
    for j, name in enumerate(task.subtask_names):
        s = int(succ[:, j].sum())
        lo, hi = wilson_interval(s, n)
        fs = first[succ[:, j], j]
        print(
            f"{name:<16}{s:>5}/{n:<4}{s / n:>8.3f}   [{lo:.3f}, {hi:.3f}]{(fs.mean() if len(fs) else float('nan')):>17.1f}"
        )
        ok &= s / n >= args.bar
    s = int(succ.all(1).sum())
    lo, hi = wilson_interval(s, n)
    print(f"{'all':<16}{s:>5}/{n:<4}{s / n:>8.3f}   [{lo:.3f}, {hi:.3f}]")
    print(f"non-finite worlds: {failed}")
    keys = [k for k in mets[0] if not k.startswith(("success_", "first_step_"))]
    for k in keys:
        v = np.concatenate([m[k] for m in mets]).astype(float)
        print(f"  {k:<26} mean {v.mean():9.3f}   max {v.max():9.3f}")
    print(f"compile {t_compile:.1f} s, rollouts {t_run:.1f} s = {n / t_run:.2f} episodes/s")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
