"""Device memory of the closed-loop evaluation program, per world, from XLA's own analysis.

    python benchmarks/eval_memory.py --image 256 --worlds 8,16 --steps 5,20       # paper image size
    python benchmarks/eval_memory.py --image 64 --worlds 8,32 --steps 5 --buffers 12  # + largest buffers

For each (image size, N worlds, T control steps) it lowers and compiles only the evaluator's
loop program (``core.Program.loop``: the scan over control steps; the reset and the finish are
separate programs whose memory is freed before the loop runs) for the Pick Transformer with
random-init params, and prints ``compiled.memory_analysis()``: arguments, outputs, temporaries
(XLA's scratch: everything the program allocates beyond its inputs and outputs), their sum
(what ``Evaluator.choose_chunk`` compares with the device's limit) per world, and, with
``--buffers K``, the K largest slices of XLA's buffer assignment with the shapes of the values
that share each over the run (``--xla_dump_to``'s ``*memory-usage-report.txt``). Works on every
backend; on the CPU the numbers are XLA:CPU's plan, which is not XLA:GPU's (fusion decides what
is materialised), so the GPU run repeats it (``benchmarks/gpu_suite.sh memory``).
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import sys
import tempfile
import time

import _common  # first: the checkout on sys.path, XLA's flags before JAX
# isort: split


def largest_buffers(dump_dir: str, k: int) -> list[str]:
    """The ``k`` largest rows of the loop's memory-usage report (XLA's ``*memory-usage-report.txt``
    next to the buffer assignment: one row per slice of an allocation, with the shapes of the values
    that share it over the program's run, largest first)."""
    files = sorted(
        glob.glob(os.path.join(dump_dir, "*memory-usage-report.txt")), key=os.path.getsize
    )
    if not files:
        return []
    rows = []
    for line in open(files[-1]):
        m = re.match(
            r"\s+[\d.]+[KMG]?i?B\(\s*\d+%\);\s+([\d.]+)([KMG]?i?B);\s+\d+;\s+(\d+); (.*)", line
        )
        if m:
            size = (
                float(m.group(1)) * {"B": 1, "KiB": 2**10, "MiB": 2**20, "GiB": 2**30}[m.group(2)]
            )
            shapes = m.group(4)
            rows.append(
                (
                    size,
                    f"{int(m.group(3)):>4} values: {shapes[:150]}{'...' if len(shapes) > 150 else ''}",
                )
            )
    rows.sort(key=lambda x: -x[0])
    return rows[:k]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--image",
        type=_common.ints,
        default=[256],
        help="global image side(s): 256 = paper, 64 = cpu/smoke scale",
    )
    p.add_argument("--worlds", type=_common.ints, default=[8, 16])
    p.add_argument("--steps", type=_common.ints, default=[5])
    p.add_argument(
        "--video",
        type=int,
        default=0,
        help="worlds recorded for video (their frames are kept per step)",
    )
    p.add_argument(
        "--buffers", type=int, default=0, help="print the K largest buffers of each program"
    )
    p.add_argument("--render-worlds", type=int, default=32)
    p.add_argument("--render-block", type=int, default=4096)
    p.add_argument(
        "--policy-worlds",
        type=int,
        default=None,
        help="worlds per gaze-MDN + policy call (Evaluator.policy_worlds; default core.POLICY_WORLDS; 0 = all)",
    )
    args = p.parse_args(argv)

    import jax
    from dail_jax import tasks
    from dail_jax.training.config import task_config
    from dail_jax.evaluation import core, inputs

    task = tasks.get_task("pick")
    dev = core.device_info()
    print(
        f"device: {dev['platform']} x{dev['count']} ({', '.join(dev['kinds'])}); jax {dev['jax']}; Pick Transformer "
        f"(paper widths), random init; camera {args.render_worlds} worlds x {args.render_block} rays per call; "
        f"policy {args.policy_worlds if args.policy_worlds is not None else core.POLICY_WORLDS} worlds per call; video {args.video}"
    )
    try:
        limit = jax.devices()[0].memory_stats()["bytes_limit"]
        print(
            f"device bytes_limit {limit / 2**30:.2f} GiB (choose_chunk plans with {core.MEMORY_FRACTION:.0%} of it)"
        )
    except Exception:  # the CPU keeps no memory stats
        pass
    print(
        f"{'image':>5}{'N':>6}{'T':>5}{'compile s':>11}{'args MiB':>10}{'out MiB':>9}{'temp MiB':>10}"
        f"{'total MiB':>11}{'MiB/world':>11}"
    )
    for size in args.image:
        cfg = task_config("pick")
        if size != 256:
            cfg.dataset.image_size = size
            cfg.model.crop_size = max(
                1, size // 4
            )  # the paper's 256 -> 64 ratio (the cpu scale: 64 -> 16)
        params, norm = _common.random_model(cfg)
        for steps in args.steps:
            ev = core.Evaluator(
                task,
                "model",
                model_config=cfg,
                steps=steps,
                video=args.video,
                render_worlds=args.render_worlds,
                block_size=args.render_block,
            )
            if args.policy_worlds is not None:
                ev.policy_worlds = args.policy_worlds
            for n in args.worlds:
                starts, _ = inputs.random_starts(task, 0, n)
                reset = ev.lower_reset(starts, n)
                loop = ev.lower_loop(params, norm, reset)
                opts = dict(ev.compiler_options)
                with tempfile.TemporaryDirectory() as d:
                    if args.buffers:
                        opts.update(
                            xla_dump_to=d,
                            xla_dump_hlo_as_text=True,
                            xla_dump_hlo_module_re=".*_program.*",
                        )
                    t0 = time.perf_counter()
                    comp = loop.compile(opts or None)
                    c_s = time.perf_counter() - t0
                    m = comp.memory_analysis()
                    a, o, t = m.argument_size_in_bytes, m.output_size_in_bytes, m.temp_size_in_bytes
                    tot = a + o + t
                    print(
                        f"{size:>5}{n:>6}{steps:>5}{c_s:>11.1f}{a / 2**20:>10.2f}{o / 2**20:>9.2f}{t / 2**20:>10.2f}"
                        f"{tot / 2**20:>11.2f}{tot / n / 2**20:>11.3f}",
                        flush=True,
                    )
                    for b, desc in largest_buffers(d, args.buffers):
                        print(f"      {b / 2**20:>9.2f} MiB  {desc}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
