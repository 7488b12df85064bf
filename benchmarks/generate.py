"""Demonstrations per minute of experiments.generate_demos (rollout + in-jit rendering + HDF5 writing).

    python benchmarks/generate.py --task pick --num 1030 --image-size 256 --batch-size 256   # one H100/H200
    python benchmarks/generate.py --task pick --num 16 --image-size 32 --batch-size 8        # 2-core CPU

Runs the real generator into a temporary file and prints one table row per
(image size, batch size): compile seconds, generation seconds after compile,
episodes kept / attempted, kept demos per minute (after compile) and the file size.
The target is 1,030 Pick demos at 256x256 in <= 5 minutes on one H100.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import _common  # noqa: F401  first: the checkout on sys.path, XLA's flags before JAX
# isort: split

import jax  # noqa: E402

from dail_jax.data import generate as demos  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--task", default="pick")
    p.add_argument("--num", type=int, default=64)
    p.add_argument("--image-size", type=_common.ints, default=[256])
    p.add_argument("--batch-size", type=_common.ints, default=[64])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--dir", default=None, help="where the temporary files go (default: system temp)"
    )
    args = p.parse_args(argv)
    dev = jax.devices()[0]
    print(f"device {dev.platform}:{dev.device_kind}  task {args.task}  num {args.num}")
    print(
        f"{'image':>6}{'batch':>7}{'compile s':>11}{'gen s':>9}{'kept':>7}{'tried':>7}{'demos/min':>11}{'MB':>9}"
    )
    for size in args.image_size:
        for b in args.batch_size:
            with tempfile.TemporaryDirectory(dir=args.dir) as d:
                path = os.path.join(d, "bench.h5")
                try:
                    s = demos.generate(
                        args.task,
                        args.num,
                        path,
                        batch_size=b,
                        image_size=size,
                        seed=args.seed,
                        progress=False,
                    )
                except demos.GenerateError as e:
                    print(f"error: {e}", file=sys.stderr)
                    return 2
                gen = s.seconds - s.compile_seconds
                mb = os.path.getsize(path) / 2**20
                print(
                    f"{size:>6}{b:>7}{s.compile_seconds:>11.1f}{gen:>9.1f}{s.kept:>7}{s.attempted:>7}"
                    f"{60.0 * s.kept / gen:>11.1f}{mb:>9.1f}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
