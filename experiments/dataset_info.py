"""Summarise a demonstration file: episodes, minutes at 10 Hz, per-subtask share and success, image stats.

    python -m experiments.dataset_info data/pick.h5 [--sample 256] [--json]

A bad file prints one line naming the file and the problem, and exits 1.
"""

from __future__ import annotations

import argparse
import json
import sys

from dail_jax.data import DatasetError, open_dataset
from dail_jax.data.info import format_summary, summarize


def main(argv=None) -> int:
    from dail_jax.runtime import guard

    return guard(_main, argv)


def _main(argv) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.dataset_info", description=__doc__.splitlines()[0]
    )
    p.add_argument("paths", nargs="+", help="HDF5 demonstration file(s)")
    p.add_argument(
        "--sample", type=int, default=256, help="frames sampled for image mean/std (default 256)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the frame sample")
    p.add_argument(
        "--check-images",
        action="store_true",
        help="also decompress and checksum every image (slow)",
    )
    p.add_argument(
        "--json", action="store_true", help="print the summary as JSON instead of a table"
    )
    args = p.parse_args(argv)
    rc = 0
    for path in args.paths:
        try:
            with open_dataset(path, check_images=args.check_images) as ds:
                s = summarize(ds, image_sample=args.sample, seed=args.seed)
        except DatasetError as e:
            print(f"error: {e}", file=sys.stderr)
            rc = 1
            continue
        print(json.dumps(s, indent=2) if args.json else format_summary(s))
    return rc


if __name__ == "__main__":
    sys.exit(main())
