"""Where the closed loop's device time goes, op by op: a ``jax.profiler`` trace of the Pick
closed loop (the evaluator's program, as ``benchmarks/evaluate.py``'s "full" row), each executed
op attributed to the part of the control step it belongs to; prints two tables.

    python benchmarks/trace_step.py                                  # CPU: 8 worlds x 3 steps
    python benchmarks/trace_step.py --worlds 1024 --steps 5          # GPU
    python benchmarks/trace_step.py --worlds 1024 --steps 5 --json /tmp/trace.json --keep /tmp/tr

How: the evaluator is compiled for N worlds and S control steps, run once (warm-up), then run again
under ``jax.profiler.trace``. The control step's parts are named scopes
(``evaluation.core.STEP_SCOPES``), so every op of the compiled loop carries them in its op_name
metadata (``compiled.as_text()``). Each op the device executed (GPU: each kernel on a stream of
``/device:GPU:k``; CPU: each thunk of the loop's module on the host's XLA threads, control flow
skipped since its children are counted) is attributed to the innermost scope in its op_name,
"other" when none (the scan's own bookkeeping), "(no op_name)" for ops XLA added without one.

Table 1, per part: ops executed per control step, device ms per control step, share of the summed
op time, mean us per op. The line under it compares the summed op time with the span from the
first op to the last: on a GPU the difference is the device idle between kernels (launch gaps,
host work), on the CPU ops of a thunk graph may overlap (a sum above the span).
Table 2: the parts' time split by the next three scopes inside them (MJX's named stages inside
"substeps": fwd_position, fwd_velocity, ..., the solver), the ten largest.
Random-initialised weights (``_common.random_model``): timing does not depend on them.
"""

from __future__ import annotations

import _common  # first: the checkout on sys.path, XLA's flags before JAX

import argparse
import collections
import glob
import gzip
import json
import os
import re
import shutil
import tempfile
import time
import warnings

import jax
from jax.profiler import ProfileData

from dail_jax import tasks
from dail_jax.evaluation import core, inputs
from dail_jax.evaluation.core import STEP_SCOPES
from dail_jax.training.config import task_config

# op_name path components that are JAX's own, not a scope of ours or MJX's
_GENERIC = re.compile(
    r"^(jit|pjit|vmap|jvp|transpose|while|body|cond|branch|closed_call|remat|checkpoint|"
    r"scan|map|xla_call|custom_jvp_call|custom_vjp_call|core_call|mul|add|sub|"
    r"dot_general|reshape|broadcast|select|gather|scatter|concatenate|slice|"
    r"dynamic_slice|dynamic_update_slice|convert_element_type|reduce|squeeze|"
    r"iota|pad)\b"
)
_CONTROL = re.compile(r"^(while|conditional|call|end: )")
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_INSTR = re.compile(r"^\s+(?:ROOT\s+)?%?([\w.\-]+) = ")
_OP_NAME = re.compile(r"metadata=\{[^}]*op_name=\"([^\"]*)\"")
_CALLS = re.compile(r"calls=%?([\w.\-]+)")


def _label(op_name: str, names) -> tuple[str, str]:
    comps = op_name.split("/")
    idx = [i for i, c in enumerate(comps) if c in names]
    if not idx:
        return "other", "-"
    i = idx[-1]
    rest = [c for c in comps[i + 1 : -1] if not _GENERIC.match(c)]
    return comps[i], "/".join(rest[:3]) if rest else "-"


def op_scopes(hlo_text: str, scopes) -> tuple[dict, dict]:
    """HLO instruction name -> (innermost of ``scopes`` in its op_name or "other", the next
    non-generic op_name components inside that scope or "-"). A fusion without op_name metadata
    of its own (XLA made it) takes the commonest label of the instructions it fuses."""
    names = set(scopes)
    part, inner = {}, {}
    comp_labels = collections.defaultdict(collections.Counter)  # computation -> label counts
    pending = []  # (instruction, the computation it calls) without op_name
    comp = None
    for line in hlo_text.splitlines():
        c = _COMPUTATION.match(line)
        if c and not line.startswith(" "):
            comp = c.group(1)
            continue
        m = _INSTR.match(line)
        if not m:
            continue
        o = _OP_NAME.search(line)
        if o:
            label = _label(o.group(1), names)
            part[m.group(1)], inner[m.group(1)] = label
            comp_labels[comp][label] += 1
        else:
            called = _CALLS.search(line)
            if called:
                pending.append((m.group(1), called.group(1)))
    for name, called in pending:
        if comp_labels[called]:
            part[name], inner[name] = comp_labels[called].most_common(1)[0][0]
    # A kernel inside an XLA:GPU command buffer (a CUDA graph) is traced under its own name, the
    # instruction's with "_" for "." and "-" (fusion.12 -> fusion_12), not under an hlo_op.
    for table in (part, inner):
        table.update({_kernel_name(k): v for k, v in list(table.items())})
    return part, inner


def _kernel_name(instruction: str) -> str:
    return instruction.replace(".", "_").replace("-", "_")


def _stats(event) -> dict:
    try:
        with warnings.catch_warnings():  # "builtin type event_stats has no __module__"
            warnings.simplefilter("ignore", DeprecationWarning)
            return dict(event.stats)
    except Exception:
        return {}


def device_ops(xspace: ProfileData, module: str, platform: str) -> list[tuple[str, float, float]]:
    """(hlo op, start ns, duration ns) of every op of ``module`` the device executed."""
    out = []
    for plane in xspace.planes:
        gpu = plane.name.startswith("/device:GPU")
        if platform == "gpu" and not gpu:
            continue
        if platform != "gpu" and not plane.name.startswith("/host:CPU"):
            continue
        lines = list(plane.lines)
        if gpu:
            streams = [ln for ln in lines if ln.name.startswith("Stream")]
            lines = streams or lines
        for line in lines:
            for e in line.events:
                st = _stats(e)
                op = st.get("hlo_op", e.name if gpu else None)
                if gpu and str(op).startswith("command_buffer"):
                    # inside a CUDA graph the hlo_op names the graph: the event names the kernel
                    op = "(copies)" if e.name.startswith("memcpy") else e.name
                if op is None or (not gpu and _CONTROL.match(str(op))):
                    continue
                mod = st.get("hlo_module")
                if mod is not None and module not in str(mod):
                    continue
                out.append((str(op), float(e.start_ns), float(e.duration_ns)))
    return out


def describe(xspace: ProfileData) -> None:
    """Prints the trace's planes and lines with a few events each (what to match when no op of
    the loop was found: another profiler version may name its stats differently)."""
    for plane in xspace.planes:
        lines = list(plane.lines)
        print(f"plane {plane.name}: {len(lines)} lines")
        for line in lines[:6]:
            evs = list(line.events)
            print(f"  line {line.name}: {len(evs)} events")
            for e in evs[:3]:
                print(f"    {e.name[:60]} {e.duration_ns:.0f} ns {list(_stats(e).items())[:6]}")


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--worlds", type=int, default=None, help="worlds (default 8 CPU, 1024 GPU)")
    p.add_argument(
        "--steps", type=int, default=None, help="control steps traced (default 3 CPU, 5 GPU)"
    )
    p.add_argument(
        "--render-cull", type=int, default=0, help="the camera's culling tile (0 = dense)"
    )
    p.add_argument("--json", default=None, help="write the tables as JSON here")
    p.add_argument(
        "--save",
        default=None,
        metavar="DIR",
        help="keep the trace (DIR/trace.xplane.pb.gz), the loop's compiled HLO (DIR/loop.hlo.gz) and "
        "DIR/meta.json, for --load",
    )
    p.add_argument(
        "--load",
        default=None,
        metavar="DIR",
        help="summarise a trace saved with --save (runs nothing; any machine)",
    )
    a = p.parse_args(argv)
    if a.load:
        try:
            with open(os.path.join(a.load, "meta.json")) as f:
                meta = json.load(f)
            with gzip.open(os.path.join(a.load, "loop.hlo.gz"), "rt") as f:
                text = f.read()
            with gzip.open(os.path.join(a.load, "trace.xplane.pb.gz"), "rb") as f:
                pb_bytes = f.read()
        except OSError as e:
            raise SystemExit(f"error: --load {a.load}: {e} (a directory written by --save)")
        print(f"device: {meta['device']}; {meta['worlds']} worlds x {meta['steps']} steps (loaded)")
        xspace = ProfileData.from_serialized_xspace(pb_bytes)
        ops = device_ops(xspace, meta["module"], meta["platform"])
        _summarise(ops, *op_scopes(text, STEP_SCOPES), meta["steps"], meta["wall"], a.json, meta)
        return
    meta, text, pb_bytes = capture(a.worlds, a.steps, a.render_cull)
    if a.save:
        os.makedirs(a.save, exist_ok=True)
        with gzip.open(os.path.join(a.save, "trace.xplane.pb.gz"), "wb") as f:
            f.write(pb_bytes)
        with gzip.open(os.path.join(a.save, "loop.hlo.gz"), "wt") as f:
            f.write(text)
        with open(os.path.join(a.save, "meta.json"), "w") as f:
            json.dump(meta, f, indent=1)
    xspace = ProfileData.from_serialized_xspace(pb_bytes)
    ops = device_ops(xspace, meta["module"], meta["platform"])
    if not ops:
        describe(xspace)
    _summarise(ops, *op_scopes(text, STEP_SCOPES), meta["steps"], meta["wall"], a.json, meta)


def capture(worlds, steps, render_cull) -> tuple[dict, str, bytes]:
    """Compile, warm up and trace the closed loop: (meta, the loop's HLO text, the xplane bytes)."""
    on_cpu = jax.devices()[0].platform == "cpu"
    n = worlds or (8 if on_cpu else 1024)
    steps = steps or (3 if on_cpu else 5)
    if n < 1 or steps < 1:
        raise SystemExit(f"error: need --worlds >= 1 and --steps >= 1, got {n} and {steps}")
    cfg = task_config("pick", None)
    task = tasks.get_task("pick")
    params, norm = _common.random_model(cfg)
    ev = core.Evaluator(task, "model", model_config=cfg, steps=steps, render_cull=render_cull)
    starts, _ = inputs.random_starts(task, 0, n)
    dev = core.device_info()
    desc = f"{dev['platform']} x{dev['count']} ({', '.join(dev['kinds'])})"
    camera = f"culled {render_cull} px" if render_cull else "dense"
    print(
        f"device: {desc}; Pick closed loop, {n} worlds x {steps} control steps traced; "
        f"camera {camera}",
        flush=True,
    )
    t0 = time.perf_counter()
    ev._compiled[n], _ = ev.compile_with_lowering(params, norm, starts, n)
    print(f"compiled in {time.perf_counter() - t0:.1f} s", flush=True)
    text = ev._compiled[n].loop.as_text()
    module = re.search(r"HloModule\s+([\w.\-]+)", text).group(1)
    ev.run(params, norm, starts, chunk=n, progress=False)  # warm-up
    tmp = tempfile.mkdtemp(prefix="dail_trace_")
    try:
        with jax.profiler.trace(tmp):
            t0 = time.perf_counter()
            ev.run(params, norm, starts, chunk=n, progress=False)
            wall = time.perf_counter() - t0
        pb = sorted(glob.glob(os.path.join(tmp, "**", "*.xplane.pb"), recursive=True))
        if not pb:
            raise SystemExit("error: the profiler wrote no .xplane.pb trace")
        with open(pb[-1], "rb") as f:
            data = f.read()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    meta = {
        "device": desc,
        "platform": dev["platform"],
        "worlds": n,
        "steps": steps,
        "camera": camera,
        "module": module,
        "wall": wall,
    }
    return meta, text, data


def _summarise(ops, part, inner, steps, wall, json_path, meta):
    if not ops:
        raise SystemExit(f"error: no op of module {meta['module']} in the trace")
    by = collections.defaultdict(lambda: [0, 0.0])
    by_inner = collections.defaultdict(lambda: [0, 0.0])
    unmatched = 0
    for op, _, dur in ops:
        k = part.get(op, "(copies)" if op == "(copies)" else None)
        if k is None:  # no op_name: an op XLA added (copies, loop bookkeeping)
            unmatched += 1
            k = "(no op_name)"
        by[k][0] += 1
        by[k][1] += dur
        by_inner[(k, inner.get(op, "-"))][0] += 1
        by_inner[(k, inner.get(op, "-"))][1] += dur
    total = sum(v[1] for v in by.values())
    span = max(s + d for _, s, d in ops) - min(s for _, s, _ in ops)
    print("\n| part | ops / step | device ms / step | share | us / op |")
    print("|---|---|---|---|---|")
    rows = []
    for k, (c, d) in sorted(by.items(), key=lambda x: -x[1][1]):
        rows.append(
            {
                "part": k,
                "ops_per_step": c / steps,
                "ms_per_step": d / steps / 1e6,
                "share": d / total,
            }
        )
        print(
            f"| {k} | {c / steps:,.0f} | {d / steps / 1e6:.2f} | {d / total:.0%} | {d / c / 1e3:.1f} |"
        )
    print(
        f"\nsum of op time {total / steps / 1e6:.2f} ms / step over {len(ops) / steps:,.0f} ops; first op to "
        f"last {span / steps / 1e6:.2f} ms / step; run wall {wall / steps * 1e3:.2f} ms / step "
        f"(reset and finish included); {unmatched} of {len(ops)} ops not found in the loop's HLO"
    )
    print("\n| part | inside | ops / step | device ms / step | share |")
    print("|---|---|---|---|---|")
    inner_rows = []
    for (k, i), (c, d) in sorted(by_inner.items(), key=lambda x: -x[1][1])[:10]:
        inner_rows.append(
            {"part": k, "inside": i, "ops_per_step": c / steps, "ms_per_step": d / steps / 1e6}
        )
        print(f"| {k} | {i} | {c / steps:,.0f} | {d / steps / 1e6:.2f} | {d / total:.0%} |")
    if json_path:
        with open(json_path, "w") as f:
            json.dump(
                {
                    **meta,
                    "parts": rows,
                    "inside": inner_rows,
                    "span_ms_per_step": span / steps / 1e6,
                    "sum_ms_per_step": total / steps / 1e6,
                },
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
