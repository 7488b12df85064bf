"""Batch-1 latency of ``Policy.act`` (the deployment runtime) for both artifact formats.

    python benchmarks/latency.py                       # full-size config: 256x256 image, 64x64 crop
    python benchmarks/latency.py --formats onnx --iters 500
    python benchmarks/latency.py --artifacts exports/pick_transformer,exports/pick_transformer_onnx

Without --artifacts it exports a randomly initialised Transformer (paper sizes; latency does
not depend on the weights' values) of the given task config to a temp dir in each format.
Timed: the whole ``act`` (input checks, inference, TCP/gripper post-processing), after
``--warmup`` calls. Prints one table row per format with the device, p50/p99/mean/max in ms,
and the host load average (other processes on a shared machine inflate the tails).
Targets: p99 <= 25 ms on 2 CPU cores, <= 3 ms on one H100/H200; 10 Hz = 100 ms budget.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

import numpy as np

import _common  # first: the checkout on sys.path, XLA's flags before JAX
# isort: split


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def _device(policy) -> str:
    if policy.format == "stablehlo":
        import jax

        d = jax.devices()[0]
        return f"jax {d.platform}: {d.device_kind if d.platform != 'cpu' else _cpu_name()}"
    prov = policy._backend._sess.get_providers()[0]
    return f"onnxruntime {prov.replace('ExecutionProvider', '')}" + (
        f": {_cpu_name()}" if prov.startswith("CPU") else ""
    )


def export_random(task: str, fmt: str, out: str, smoke: bool) -> str:

    from dail_jax.training.config import task_config
    from dail_jax.deploy.export import export_policy

    cfg = task_config(
        task,
        ("smoke" if smoke else None)
        if task != "knot_tying"
        else ("grasp,smoke" if smoke else "grasp"),
    )
    params, norm = _common.random_model(cfg)
    export_policy(cfg, params, norm, out, fmt)
    return out


def measure(policy, iters: int, warmup: int, seed: int = 0) -> np.ndarray:
    h, w, _ = policy.image_shape
    rng = np.random.default_rng(seed)
    imgs = rng.integers(0, 256, (8, h, w, 3), dtype=np.uint8)
    s = np.array([0.4, 0.2, 0.25, -1, 0, 1, 0, 1, 0, 30], np.float32)
    for i in range(warmup):
        policy.act(imgs[i % 8], s, s)
    out = np.empty(iters)
    for i in range(iters):
        t = time.perf_counter()
        policy.act(imgs[i % 8], s + np.float32(0.001 * (i % 10)), s)
        out[i] = (time.perf_counter() - t) * 1e3
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--formats", default="stablehlo,onnx")
    p.add_argument(
        "--artifacts", default=None, help="comma list of existing artifact dirs (skips export)"
    )
    p.add_argument("--task", default="pick")
    p.add_argument(
        "--smoke", action="store_true", help="small config (64x64 image) instead of the paper's"
    )
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument(
        "--onnx-threads", type=int, default=None, help="onnxruntime intra-op threads (default: all)"
    )
    args = p.parse_args(argv)

    from tqdm import tqdm

    from dail_jax.deploy.runtime import Policy

    tmp = tempfile.mkdtemp(prefix="dail_latency_")
    if args.artifacts:
        paths = _common.names(args.artifacts)
    else:
        paths = []
        for fmt in tqdm(_common.names(args.formats), desc="export", unit="format"):
            t = time.perf_counter()
            paths.append(export_random(args.task, fmt, os.path.join(tmp, fmt), args.smoke))
            tqdm.write(f"exported {fmt} in {time.perf_counter() - t:.1f} s")
    rows = []
    for path in paths:
        t = time.perf_counter()
        pol = Policy.load(path, onnx_threads=args.onnx_threads)
        load_s = time.perf_counter() - t
        ms = measure(pol, args.iters, args.warmup)
        h, w, _ = pol.image_shape
        crop = pol.metadata["config"]["model"]["crop_size"]
        rows.append(
            (
                pol.format,
                _device(pol),
                f"{w}x{h}/{crop}",
                load_s,
                np.percentile(ms, 50),
                np.percentile(ms, 99),
                ms.mean(),
                ms.max(),
                int(np.sum(ms > 100.0)),
            )
        )
    load = os.getloadavg()
    print(
        f"\nPolicy.act batch-1 latency, {args.iters} calls after {args.warmup} warm-up; host {os.cpu_count()} CPUs, "
        f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    print(
        f"{'format':<10} {'device':<48} {'image/crop':<11} {'load s':>7} {'p50 ms':>8} {'p99 ms':>8} "
        f"{'mean ms':>8} {'max ms':>8} {'>100ms':>7}"
    )
    for r in rows:
        print(
            f"{r[0]:<10} {r[1][:48]:<48} {r[2]:<11} {r[3]:>7.2f} {r[4]:>8.2f} {r[5]:>8.2f} {r[6]:>8.2f} {r[7]:>8.2f} {r[8]:>7d}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
