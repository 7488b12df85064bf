"""Convert between dail_jax HDF5 demonstrations and the LeRobot dataset v3.0 layout.

    python -m experiments.lerobot_convert export data/pick.h5 out/pick_lerobot [--crf 18] [--overwrite]
    python -m experiments.lerobot_convert import out/pick_lerobot data/pick_roundtrip.h5

Needs the optional extra: pip install 'dail_jax[lerobot]'. Images go through H.264 (lossy);
state, gaze, action, gripper and labels round-trip exactly. Errors print one line and exit 1.
"""

from __future__ import annotations

import argparse
import sys

from dail_jax.data import DatasetError


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.lerobot_convert", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="HDF5 file -> LeRobot v3.0 directory")
    e.add_argument("src", help="HDF5 demonstration file")
    e.add_argument("dst", help="output directory (created atomically)")
    e.add_argument("--crf", type=int, default=18, help="H.264 quality, lower = better/larger (default 18)")
    e.add_argument("--gop", type=int, default=2, help="keyframe interval in frames (default 2: fast seeking)")
    e.add_argument("--overwrite", action="store_true", help="replace dst if it exists")
    i = sub.add_parser("import", help="LeRobot v3.0 directory (exported by dail_jax) -> HDF5 file")
    i.add_argument("src", help="LeRobot dataset directory")
    i.add_argument("dst", help="output HDF5 file (written atomically)")
    i.add_argument("--no-timestamp", action="store_true", help="omit created_utc (byte-identical output)")
    args = p.parse_args(argv)
    try:
        from dail_jax.data import lerobot

        if args.cmd == "export":
            out = lerobot.export_lerobot(args.src, args.dst, crf=args.crf, gop=args.gop, overwrite=args.overwrite,
                                         progress=True)
        else:
            out = lerobot.import_lerobot(args.src, args.dst, progress=True, timestamp=not args.no_timestamp)
    except DatasetError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
