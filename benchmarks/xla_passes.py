"""Where XLA's compile time goes, pass by pass, from a log written with its per-pass timers on.

    TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=hlo_pass_pipeline=1 \\
        python benchmarks/evaluate.py --sizes 8 --steps 3 --cpu-worlds '' --reps 1 --no-components > log.txt 2>&1
    python benchmarks/xla_passes.py log.txt                  # the module with the most pass time
    python benchmarks/xla_passes.py log.txt --module jit__program --top 40

Why: on a GPU, XLA's HLO passes (which include the GEMM/convolution autotuners) were most of
the evaluation loop's compile (11.5 of 15.8 s on an H200, benchmarks/results/2026-12-16_h200_xla_passes/),
and which pass dominates decides what to cut. XLA logs each pipeline (``Running HLO pass pipeline
on module M: P``) and times nested pipelines and passes with the same ``HLO pass: NAME time:``
line, so nested pipelines are left out of the sum (a naive total counts their passes twice).
``gpu_suite.sh compile``'s ``new_cold`` row writes such a log.

XLA compiles other modules while a pass runs (the autotuners compile each candidate kernel as
its own module, on a pool of threads), so a pass line belongs to the module its *thread* last
started a pipeline for. The second table times each pipeline of the module by the clock, from its
start line to the module's next pipeline on the same thread (the last one has no end and is not
listed), with the module families compiled meanwhile: which candidates the autotuners compiled.
On one H200 (2026-12-17; raw output in benchmarks/results/2026-12-17_h200_xla_passes/) the
``config-assigner`` pass, where XLA:GPU's GEMM and convolution autotuners run, was 6.5 of the
evaluation loop's 9.5 s of HLO passes.
"""

from __future__ import annotations

import argparse
import collections
import re
import sys

_UNIT = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0}
_PIPELINE = re.compile(r"Running HLO pass pipeline on module (\S+): (.*)$")
_PASS = re.compile(r"HLO pass: (.*?) time: ([0-9.]+) (us|ms|s|min) ")
_START = re.compile(r"\] {2,}HLO pass ([^:].*)$")
# glog's prefix: severity + MMDD, wall time, thread id (lines without one share thread None)
_PREFIX = re.compile(r"^[IWEF]\d{4} (\d\d):(\d\d):(\d\d(?:\.\d+)?)\s+(\d+) ")


def _clock(line):
    """(seconds since midnight or None, thread id or None) of a glog line."""
    m = _PREFIX.match(line)
    if not m:
        return None, None
    return int(m.group(1)) * 3600 + int(m.group(2)) * 60 + float(m.group(3)), m.group(4)


def family(module: str) -> str:
    """``gemm_fusion_dot.12_computation`` -> ``gemm_fusion_dot``: one name for XLA's numbered copies."""
    return re.sub(r"([._]\d+)+(_computation)?$", "", module)


def pass_times(lines):
    """({module: {pass: seconds}}, pipeline names) from log lines, nested pipelines' own lines excluded.

    Per thread, a stack of the passes started (``  HLO pass NAME``), each with the module it
    started in (a thread compiles autotuning candidates inside a pass of another module): a pass
    whose start is followed by ``Running HLO pass pipeline ...: NAME`` is a nested pipeline, and its
    time line (the sum of its passes) is left out. A pass may share its pipeline's name (XLA:GPU's ``config-assigner``
    pass, where the autotuners run, is the only pass of the ``config-assigner`` pipeline), so
    the name alone does not decide. A log without start lines falls back to leaving out every
    name that is also a pipeline's."""
    module, stack, pipelines = {}, collections.defaultdict(list), set()  # per thread
    raw = collections.defaultdict(collections.Counter)
    for line in lines:
        _, thread = _clock(line)
        m = _PIPELINE.search(line)
        if m:
            module[thread] = m.group(1)
            name = m.group(2).strip()
            pipelines.add(name)
            if stack[thread] and stack[thread][-1][0] == name:
                stack[thread][-1][1] = True  # the pass just started is this pipeline
            continue
        m = _START.search(line)
        if m and thread in module:
            stack[thread].append([m.group(1).strip(), False, module[thread]])
            continue
        m = _PASS.search(line)
        if not m or thread not in module:
            continue
        name, seconds = m.group(1), float(m.group(2)) * _UNIT[m.group(3)]
        if stack[thread] and stack[thread][-1][0] == name:
            _, nested, owner = stack[thread].pop()  # the module the pass started in (the thread may
            if not nested:  # have compiled autotuning candidates meanwhile)
                raw[owner][name] += seconds
        elif name not in pipelines:  # no start line for it: the name decides
            raw[module[thread]][name] += seconds
    return {mod: collections.Counter(c) for mod, c in raw.items()}, pipelines


def pipeline_walls(lines, module):
    """[(seconds, pipeline, {family: (modules, pipelines run)})] for ``module``'s pipelines, by the
    clock: each from its start line to the module's next pipeline start on the same thread; the
    families are the other modules XLA compiled meanwhile (pipelines run ~ compile work)."""
    starts = []  # (time, thread, pipeline) of the module's pipelines
    others = []  # (time, module) of every other module's pipeline starts
    for line in lines:
        m = _PIPELINE.search(line)
        t, thread = _clock(line)
        if not m or t is None:
            continue
        if m.group(1) == module:
            starts.append((t, thread, m.group(2).strip()))
        else:
            others.append((t, m.group(1)))
    out = []
    for i, (t0, thread, name) in enumerate(starts):
        t1 = next((t for t, th, _ in starts[i + 1 :] if th == thread), None)
        if t1 is None:
            continue
        fams = collections.defaultdict(list)
        for t, mod in others:
            if t0 <= t < t1:
                fams[family(mod)].append(mod)
        out.append(
            (max(t1 - t0, 0.0), name, {f: (len(set(ms)), len(ms)) for f, ms in fams.items()})
        )
    return sorted(out, key=lambda r: -r[0])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    p.add_argument("log", help="a log written with TF_CPP_VMODULE=hlo_pass_pipeline=1")
    p.add_argument("--module", help="XLA module name (default: the one with the most pass time)")
    p.add_argument("--top", type=int, default=25, help="passes to list (default 25)")
    args = p.parse_args(argv)
    try:
        with open(args.log, errors="replace") as f:
            lines = f.readlines()
        times, _ = pass_times(lines)
    except OSError as e:
        print(f"xla_passes: cannot read {args.log}: {e.strerror}", file=sys.stderr)
        return 2
    if not times:
        print(
            f"xla_passes: no per-pass lines in {args.log}; write it with TF_CPP_MIN_LOG_LEVEL=0 "
            "TF_CPP_VMODULE=hlo_pass_pipeline=1",
            file=sys.stderr,
        )
        return 2
    totals = {mod: sum(c.values()) for mod, c in times.items()}
    module = args.module or max(totals, key=totals.get)
    if module not in times:
        print(
            f"xla_passes: no module {module!r} in the log; it has: {', '.join(sorted(times))}",
            file=sys.stderr,
        )
        return 2
    print(
        "modules by pass time: "
        + ", ".join(f"{m} {t:.2f} s" for m, t in sorted(totals.items(), key=lambda kv: -kv[1])[:6])
    )
    total = totals[module]
    print(f"\n{module}: {total:.2f} s in {len(times[module])} passes\n")
    print(f"{'s':>8} {'%':>6}  pass")
    for name, s in times[module].most_common(args.top):
        print(f"{s:8.3f} {100 * s / total:5.1f}%  {name}")
    walls = pipeline_walls(lines, module)
    if walls:
        print(
            f"\n{module}'s pipelines by the clock ({sum(w for w, _, _ in walls):.2f} s in all but the last; "
            "modules compiled meanwhile, by family)\n"
        )
        print(f"{'s':>8}  pipeline")
        for w, name, fams in walls[: min(args.top, 10)]:
            meanwhile = ", ".join(
                f"{f} {n} modules/{k:,} pipelines"
                for f, (n, k) in sorted(fams.items(), key=lambda kv: -kv[1][1])[:4]
            )
            print(f"{w:8.2f}  {name}" + (f"  [{meanwhile}]" if meanwhile else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
