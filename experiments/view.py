"""Interactive MuJoCo viewer (passive) of a task scene, arms holding their home pose.

    python -m experiments.view --task pick        # needs a display

The scene is the same XML the MJX env loads (assets/<task>.xml), stepped with
plain C MuJoCo; the position servos hold the home pose, so you can drag
objects (double-click, ctrl + right-drag) and watch the grippers and contacts.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None) -> int:
    from dail_jax.sim import constants as C

    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--task", default="pick", help="scene name: assets/<task>.xml (pick, base_scene, ...)"
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=0.0,
        help="close after this many seconds (0 = until closed)",
    )
    args = p.parse_args(argv)
    xml = os.path.join(C.ASSETS_DIR, f"{args.task}.xml")
    if not os.path.exists(xml):
        have = sorted(
            f[:-4]
            for f in os.listdir(C.ASSETS_DIR)
            if f.endswith(".xml") and not f.startswith("ur5_")
        )
        print(
            f"error: no scene for task {args.task!r} ({xml} missing); available: {', '.join(have)}",
            file=sys.stderr,
        )
        return 2
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        print(
            "error: no display (DISPLAY/WAYLAND_DISPLAY unset); the viewer needs a desktop session or X forwarding "
            "(ssh -X). Use `python -m experiments.run_default` for a headless MP4 instead.",
            file=sys.stderr,
        )
        return 1
    if os.environ.get("MUJOCO_GL", "").lower() == "disable":
        os.environ.pop(
            "MUJOCO_GL"
        )  # the Makefile disables GL for headless runs; the viewer needs it

    import mujoco
    import mujoco.viewer

    from dail_jax.sim import mujoco_cpu

    m = mujoco_cpu.load_model(xml)
    d = mujoco_cpu.home_data(m)
    try:
        viewer = mujoco.viewer.launch_passive(m, d)
    except Exception as e:  # GLFW/OpenGL failures come as assorted exception types
        print(
            f"error: could not open the MuJoCo viewer: {str(e).splitlines()[0] if str(e) else type(e).__name__}",
            file=sys.stderr,
        )
        return 1
    t_end = time.time() + args.seconds if args.seconds > 0 else float("inf")
    with viewer:
        while viewer.is_running() and time.time() < t_end:
            t0 = time.time()
            for _ in range(C.SUBSTEPS):
                mujoco.mj_step(m, d)
            viewer.sync()
            time.sleep(max(0.0, C.CONTROL_DT - (time.time() - t0)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
