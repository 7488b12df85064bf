"""Convert between dail_jax HDF5 demonstrations and the LeRobot dataset v3.0 layout.

    python -m experiments.lerobot_convert export data/pick.h5 out/pick_lerobot [--crf 18] [--force]
    python -m experiments.lerobot_convert import out/pick_lerobot data/pick_roundtrip.h5

Needs the optional extra: pip install 'dail_jax[lerobot]'. Images go through H.264 (lossy);
state, gaze, action, gripper and labels round-trip exactly. A bad input file prints one line and
exits 1; a dst that is not a previous output of the same direction (a LeRobot export, an HDF5
demonstration file) is refused in one line with exit 2 unless --force.
"""

from __future__ import annotations

import argparse
import sys

from dail_jax.data import DatasetError


def main(argv=None) -> int:
    from dail_jax.runtime import guard

    return guard(_main, argv)  # a refused dst or another expected failure: one line, exit 2


def _main(argv) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.lerobot_convert", description=__doc__.splitlines()[0]
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="HDF5 file -> LeRobot v3.0 directory")
    e.add_argument("src", help="HDF5 demonstration file")
    e.add_argument("dst", help="output directory (created atomically)")
    e.add_argument(
        "--crf", type=int, default=18, help="H.264 quality, lower = better/larger (default 18)"
    )
    e.add_argument(
        "--gop", type=int, default=2, help="keyframe interval in frames (default 2: fast seeking)"
    )
    e.add_argument(
        "--force",
        "--overwrite",
        dest="force",
        action="store_true",
        help="replace dst even if it is not a previous export",
    )
    i = sub.add_parser("import", help="LeRobot v3.0 directory (exported by dail_jax) -> HDF5 file")
    i.add_argument("src", help="LeRobot dataset directory")
    i.add_argument("dst", help="output HDF5 file (written atomically)")
    i.add_argument(
        "--no-timestamp", action="store_true", help="omit created_utc (byte-identical output)"
    )
    i.add_argument(
        "--force", action="store_true", help="replace dst even if it is not a demonstration file"
    )
    args = p.parse_args(argv)
    try:
        from dail_jax.data import lerobot

        if args.cmd == "export":
            out = lerobot.export_lerobot(
                args.src, args.dst, crf=args.crf, gop=args.gop, overwrite=args.force, progress=True
            )
        else:
            out = lerobot.import_lerobot(
                args.src,
                args.dst,
                progress=True,
                timestamp=not args.no_timestamp,
                overwrite=args.force,
            )
    except DatasetError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
