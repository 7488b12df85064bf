"""Train-step throughput (samples/s) per model, beside a PyTorch twin of the Transformer policy.

    python benchmarks/train.py                       # pick config, batch 64, float32, all models + torch
    python benchmarks/train.py --batch 64 --steps 30 --dtype bfloat16
    python benchmarks/train.py --no-torch --models transformer
    python benchmarks/train.py --models transformer --no-torch --no-policy --data host,device --data-batches 64,512

Rows:
  jax   <model>  full    the real dail_jax.training.loop step: gaze MDN on the 256x256 image + foveation +
                         policy on the 64x64 crop + both losses + RAdam, one jit, donated state
  jax   <model>  policy  policy only (crop given): conv blocks -> model -> Zhang loss -> RAdam
  torch transformer policy  the same policy, written layer for layer in PyTorch (same shapes and
                         parameter count, post-LN encoder, same loss, torch.optim.RAdam),
                         torch.compile'd; compare with the jax "policy" row on the same device

  jax   <model>  hdf5    the full step fed as ``train.run`` feeds it from an HDF5 file (written
                         first, synthetic episodes, uncompressed): the per-step host loader
                         (gather + prefetch thread + host-to-device copy)
  jax   <model>  device  the same file loaded into device memory once (``train.data_on_device``),
                         batches gathered inside the jitted step

Each row: compile/warm-up steps first (not timed), then ``--steps`` timed steps
synchronised at the end (jax: block_until_ready; torch: cuda.synchronize).
Torch is a benchmark-only dependency (not in pyproject); the torch row is
skipped with a note when torch is missing. Runs on whatever device JAX/torch
pick (GPU if present).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import _common  # noqa: F401  first: the checkout on sys.path, XLA's flags before JAX
# isort: split

import jax  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from dail_jax.training import losses  # noqa: E402
from dail_jax.training.config import set_override, task_config  # noqa: E402
from dail_jax.models import get_model  # noqa: E402
from dail_jax.training import loop as train  # noqa: E402
from dail_jax.training.data import synthetic_episode  # noqa: E402
from dail_jax.tasks import task_names  # noqa: E402


def make_config(args, model_name):
    cfg = task_config(args.task, "pick_up" if args.task == "knot_tying" else None)
    cfg.model.name = model_name
    cfg.model.dtype = args.dtype
    cfg.train.batch_size_per_device = args.batch
    for o in args.override:
        k, v = o.split("=", 1)
        set_override(cfg, k, v)
    return cfg


def fake_batch(cfg, n, seed=0):
    """n steps with the real layout (synthetic episodes), as numpy."""
    rng = np.random.default_rng(seed)
    size = int(cfg.dataset.image_size)
    eps, got = [], 0
    while got < n:
        e = synthetic_episode(rng, 32, size)
        eps.append(e)
        got += 32
    return {k: np.concatenate([e[k] for e in eps])[:n] for k in eps[0]}


def policy_inputs(cfg, n):
    """(crop in [0, 1], state, action, close) for the policy-only rows: crops around the recorded gaze."""
    from dail_jax.models.foveation import foveate

    b = fake_batch(cfg, n)
    crop = np.asarray(foveate(b["image"], b["gaze"], cfg.model.crop_size)) / 255.0
    return crop.astype(np.float32), b["state"], b["action"], b["gripper_close"]


def _time(fn, steps, warmup, sync):
    for _ in range(warmup):
        fn()
    sync()
    t = time.perf_counter()
    for _ in range(steps):
        fn()
    sync()
    return (time.perf_counter() - t) / steps


# ----------------------------------------------------------------------------- jax


def bench_jax_full(cfg, args):
    par = train.Parallel.over()
    gbs = args.batch * par.num_devices
    b = fake_batch(cfg, gbs)
    norm = train_norm(b)
    tx = train.make_optimizer(cfg, 10**6)
    step, _ = train.compile_steps(cfg, tx, par, 10**6)
    fake = type("D", (), {"norm": norm})()
    state = par.put_replicated(train.init_state(cfg, fake, tx))
    batch = par.put_batch({k: b[k] for k in ("image", "state", "gaze", "action", "gripper_close")})
    box = {"s": state, "m": None}

    def one():
        box["s"], box["m"] = step(box["s"], batch)

    dt = _time(one, args.steps, args.warmup, lambda: jax.block_until_ready(box["s"]))
    return gbs, dt


def write_synthetic_hdf5(cfg, path, rows):
    """An uncompressed dail_jax HDF5 file of synthetic episodes (32 steps each) with >= rows steps."""
    from dail_jax.data import DatasetMeta, Episode, write_dataset

    rng = np.random.default_rng(0)
    size = int(cfg.dataset.image_size)
    eps = []
    for i in range(-(-rows // 32)):
        e = synthetic_episode(rng, 32, size)
        eps.append(
            Episode(
                images=e["image"],
                state=e["state"],
                gaze=e["gaze"],
                action=e["action"],
                gripper_close=e["gripper_close"].astype(np.uint8),
                subtask=np.zeros(32, np.int8),
                success=np.ones(1, bool),
                seed=i,
                initial_qpos=np.zeros(3),
                initial_qvel=np.zeros(3),
            )
        )
    write_dataset(
        path,
        DatasetMeta(task="pick", subtask_names=("pick",), image_size=(size, size)),
        eps,
        compression="none",
    )
    return path


def bench_jax_data(cfg, args, path, batch, mode):
    """The full step at per-device ``batch`` fed from the HDF5 file by the host loader (``hdf5``)
    or from device memory (``device``), as train.run does. -> (global batch, s/step, load s)."""
    from dail_jax.data.loader import prefetch
    from dail_jax.training.data import open_train_data

    cfg = cfg.copy_and_resolve_references()
    cfg.dataset.path = path
    cfg.dataset.val_fraction = 0.0
    cfg.train.batch_size_per_device = batch
    data = open_train_data(cfg)
    par = train.Parallel.over()
    gbs = batch * par.num_devices * int(cfg.train.grad_accum_steps)
    spe = data.train.num_steps // gbs
    if spe < 1:
        raise SystemExit(
            f"error: the benchmark file has {data.train.num_steps} steps, fewer than a batch of {gbs}"
        )
    tx = train.make_optimizer(cfg, 10**6)
    on_device = mode == "device"
    step, _ = train.compile_steps(cfg, tx, par, 10**6, on_device)
    box = {"s": par.put_replicated(train.init_state(cfg, data, tx))}
    order = (0, 0, spe, gbs, gbs, 0)
    t0 = time.perf_counter()
    if on_device:
        arrays = par.put_replicated(data.train.arrays())
        jax.block_until_ready(arrays)
        rows = train._train_rows(data, *order)

        def one():
            box["s"], _ = step(box["s"], arrays, par.put_batch(next(rows)))
    else:
        batches = prefetch(train._train_batches(data, *order), name="bench-prefetch")

        def one():
            box["s"], _ = step(box["s"], par.put_batch(next(batches)))

    load = time.perf_counter() - t0
    return gbs, _time(one, args.steps, args.warmup, lambda: jax.block_until_ready(box["s"])), load


def train_norm(b):
    return {
        "state_mean": b["state"].mean(0),
        "state_std": np.maximum(b["state"].std(0), 1e-4),
        "action_mean": b["action"].mean(0),
        "action_std": np.maximum(b["action"].std(0), 1e-4),
    }


def jax_policy_step(cfg):
    """Policy-only train step (crop precomputed): what the torch twin implements."""
    policy = get_model(cfg.model.name, cfg)
    tx = optax.radam(cfg.optim.lr, b1=cfg.optim.b1, b2=cfg.optim.b2, eps=cfg.optim.eps)
    w = {k: float(cfg.loss[k]) for k in ("l2", "l1", "angular", "gripper")}

    def step(params, opt_state, rng, crop, state, action, close):
        rng, sub = jax.random.split(rng)

        def obj(p):
            out = policy.apply(p, crop, state, train=True, rng=sub)
            return losses.policy_loss(out["action"], action, out["gripper_logit"], close, w)[
                "total"
            ].mean()

        loss, g = jax.value_and_grad(obj)(params)
        upd, opt_state = tx.update(g, opt_state, params)
        return optax.apply_updates(params, upd), opt_state, rng, loss

    return policy, tx, jax.jit(step, donate_argnums=(0, 1, 2))


def bench_jax_policy(cfg, args, inputs):
    policy, tx, step = jax_policy_step(cfg)
    params = jax.device_put(policy.init(jax.random.PRNGKey(0)))
    opt = tx.init(params)
    rng = jax.random.PRNGKey(1)
    dev = [jax.device_put(x) for x in inputs]
    box = {"p": params, "o": opt, "r": rng}

    def one():
        box["p"], box["o"], box["r"], _ = step(box["p"], box["o"], box["r"], *dev)

    return _time(one, args.steps, args.warmup, lambda: jax.block_until_ready(box["p"]))


# ----------------------------------------------------------------------------- torch twin


def torch_twin(cfg):
    """The Transformer policy of models/transformer.py, layer for layer, in PyTorch."""
    import torch
    from torch import nn

    m = cfg.model

    class ChannelLN(nn.Module):  # LayerNorm over channels at each pixel (NCHW)
        def __init__(self, c):
            super().__init__()
            self.ln = nn.LayerNorm(c, eps=1e-6)

        def forward(self, x):
            return self.ln(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)

    def block(cin, c):
        return nn.Sequential(
            nn.Conv2d(cin, c, 3, 1, 1),
            ChannelLN(c),
            nn.ReLU(),
            nn.Conv2d(c, c, 3, 2, 1),
            ChannelLN(c),
            nn.ReLU(),
        )

    class Layer(nn.Module):
        def __init__(self, d, h, ff, p):
            super().__init__()
            self.h = h
            self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))
            self.ln1, self.ln2 = nn.LayerNorm(d, eps=1e-6), nn.LayerNorm(d, eps=1e-6)
            self.f1, self.f2 = nn.Linear(d, ff), nn.Linear(ff, d)
            self.drop = nn.Dropout(p)

        def forward(self, x):
            b, t, d = x.shape
            sh = lambda y: y.view(b, t, self.h, d // self.h).transpose(1, 2)
            q, k, v = sh(self.q(x)), sh(self.k(x)), sh(self.v(x))
            w = torch.softmax(q @ k.transpose(-1, -2) / (d // self.h) ** 0.5, dim=-1)
            a = self.o((w @ v).transpose(1, 2).reshape(b, t, d))
            x = self.ln1(x + self.drop(a))
            return self.ln2(x + self.drop(self.f2(torch.relu(self.f1(x)))))

    class Policy(nn.Module):
        def __init__(self):
            super().__init__()
            chans = [3] + list(m.conv_channels)
            self.conv = nn.Sequential(*[block(a, b) for a, b in zip(chans[:-1], chans[1:])])
            self.embed = nn.Linear(23, m.d_model)
            self.layers = nn.ModuleList(
                [Layer(m.d_model, m.num_heads, m.d_ff, m.dropout) for _ in range(m.num_layers)]
            )
            self.h1 = nn.Linear(23 * m.d_model, m.mlp_hidden)
            self.h2 = nn.Linear(m.mlp_hidden, 16)
            self.register_buffer("eye", torch.eye(22))

        def forward(self, crop, state):
            img = self.conv(crop).mean(dim=(2, 3))
            b = state.shape[0]
            tok = self.embed(torch.cat([state[..., None], self.eye.expand(b, 22, 22)], -1))
            x = torch.cat([img[:, None], tok], 1)
            for layer in self.layers:
                x = layer(x)
            out = self.h2(torch.relu(self.h1(x.reshape(b, -1)))).float()
            return out[:, :14], out[:, 14:]

    return Policy()


def torch_loss(pred, target, logit, y, w, eps=1e-7):
    import torch

    d = pred - target
    pn = torch.sqrt((pred**2).sum(-1) + eps)
    tn = torch.sqrt((target**2).sum(-1) + eps)
    cos = ((pred * target).sum(-1) / (pn * tn)).clamp(-1 + eps, 1 - eps)
    bce = (torch.nn.functional.softplus(logit) - y * logit).sum(-1)
    return (
        w["l2"] * (d**2).sum(-1)
        + w["l1"] * d.abs().sum(-1)
        + w["angular"] * torch.arccos(cos)
        + w["gripper"] * bce
    ).mean()


def bench_torch(cfg, args, inputs):
    import torch

    from dail_jax.models import count_model_params

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    torch.set_float32_matmul_precision("high" if args.matmul_precision == "tf32" else "highest")
    torch.manual_seed(0)
    model = torch_twin(cfg).to(dev)
    n_torch = sum(p.numel() for p in model.parameters())
    n_jax = count_model_params("transformer", cfg)
    if n_torch != n_jax:
        raise AssertionError(f"torch twin has {n_torch} parameters, the jax Transformer {n_jax}")
    if dev == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = False  # same precision as jax's default float32
        torch.backends.cudnn.allow_tf32 = False
    opt = torch.optim.RAdam(
        model.parameters(), lr=cfg.optim.lr, betas=(cfg.optim.b1, cfg.optim.b2), eps=cfg.optim.eps
    )
    w = {k: float(cfg.loss[k]) for k in ("l2", "l1", "angular", "gripper")}
    crop, state, action, close = (torch.from_numpy(np.asarray(x)).to(dev) for x in inputs)
    crop = crop.permute(0, 3, 1, 2).contiguous()
    amp = args.dtype == "bfloat16"

    def fwd_loss(crop, state, action, close):
        with torch.autocast(dev, dtype=torch.bfloat16, enabled=amp):
            a, g = model(crop, state)
        return torch_loss(a.float(), action, g.float(), close, w)

    fwd_loss_c = torch.compile(fwd_loss)
    opt_step = torch.compile(opt.step) if not args.torch_eager_opt else opt.step

    def one():
        loss = fwd_loss_c(crop, state, action, close)
        loss.backward()
        opt_step()
        opt.zero_grad(set_to_none=True)

    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    return _time(one, args.steps, args.warmup, sync), dev, torch.__version__


# ----------------------------------------------------------------------------- main

HEADER = f"{'framework':<24} {'device':<28} {'model':<13} {'step':<7} {'batch':>5} {'ms/step':>9} {'samples/s':>10}"


def _format_row(row) -> str:
    fw, d, name, what, bs, dt = row
    return f"{fw:<24} {d:<28} {name:<13} {what:<7} {bs:>5} {dt * 1e3:>9.2f} {bs / dt:>10.1f}"


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--task", default="pick", choices=task_names())
    p.add_argument("--models", default="transformer,baseline,baseline_gap")
    p.add_argument("--batch", type=int, default=64, help="per-device batch (paper: 64)")
    p.add_argument("--steps", type=int, default=20, help="timed steps per row")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps (compile) per row")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument(
        "--matmul-precision",
        default="float32",
        choices=["float32", "tf32"],
        help="float32 matmuls for BOTH frameworks (like for like; JAX's GPU default is TF32, "
        "torch's is full float32) or TF32 for both",
    )
    p.add_argument("--no-torch", action="store_true", help="skip the PyTorch twin")
    p.add_argument("--no-full", action="store_true", help="skip the full (gaze + policy) jax rows")
    p.add_argument(
        "--torch-eager-opt", action="store_true", help="don't torch.compile the optimizer step"
    )
    p.add_argument("--no-policy", action="store_true", help="skip the policy-only jax rows")
    p.add_argument(
        "--data",
        default="",
        help="comma list of hdf5,device: the full step fed from an HDF5 file "
        "by the host loader and from device memory (train.data_on_device), side by side",
    )
    p.add_argument("--data-batches", default="64,512", help="per-device batches of the --data rows")
    p.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. --override model.dropout=0.0 (repeatable)",
    )
    args = p.parse_args(argv)

    jax.config.update(
        "jax_default_matmul_precision",
        "tensorfloat32" if args.matmul_precision == "tf32" else "float32",
    )
    rows = []

    def emit(
        row,
    ):  # print each row as soon as it is measured: a time limit then loses only the rest
        if not rows:
            print(
                f"\ntrain-step throughput: task {args.task}, {args.dtype}, matmul {args.matmul_precision}, "
                f"per-device batch {args.batch}, "
                f"{args.steps} timed steps after {args.warmup} warm-up"
            )
            print(HEADER)
        rows.append(row)
        print(_format_row(row), flush=True)

    dev = jax.devices()[0]
    jax_dev = f"{dev.platform}:{dev.device_kind}"
    models = _common.names(args.models)
    for name in models:
        cfg = make_config(args, name)
        inputs = policy_inputs(cfg, args.batch)
        if not args.no_full:
            gbs, dt = bench_jax_full(cfg, args)
            emit(
                (
                    "jax " + jax.__version__,
                    f"{jax_dev} x{jax.device_count()}",
                    name,
                    "full",
                    gbs,
                    dt,
                )
            )
        if not args.no_policy:
            dt = bench_jax_policy(cfg, args, inputs)
            emit(("jax " + jax.__version__, jax_dev, name, "policy", args.batch, dt))
        modes = _common.names(args.data)
        if modes:
            import tempfile

            batches = _common.ints(args.data_batches)
            with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
                t0 = time.perf_counter()
                path = write_synthetic_hdf5(
                    cfg,
                    os.path.join(tmp, "bench.h5"),
                    4 * max(batches) * jax.device_count() * int(cfg.train.grad_accum_steps),
                )
                print(
                    f"benchmark file {path}: {os.path.getsize(path) / 2**30:.2f} GiB written in "
                    f"{time.perf_counter() - t0:.1f} s",
                    flush=True,
                )
                for b in batches:
                    for mode in modes:
                        if mode not in ("hdf5", "device"):
                            raise SystemExit(
                                f"error: --data takes hdf5 and/or device, got {mode!r}"
                            )
                        gbs, dt, load = bench_jax_data(cfg, args, path, b, mode)
                        emit(
                            (
                                "jax " + jax.__version__,
                                f"{jax_dev} x{jax.device_count()}",
                                name,
                                mode,
                                gbs,
                                dt,
                            )
                        )
                        if mode == "device":
                            print(f"  (device load {load:.1f} s)", flush=True)
    torch_note = None
    if not args.no_torch:
        try:
            import torch
        except ImportError:
            torch_note = (
                "torch not installed: twin skipped (pip install torch; benchmark-only dependency)"
            )
        else:
            cfg = make_config(args, "transformer")
            dt, tdev, tver = bench_torch(cfg, args, policy_inputs(cfg, args.batch))
            name = torch.cuda.get_device_name() if tdev == "cuda" else "cpu"
            emit(
                (
                    f"torch {tver} (compile)",
                    f"{tdev}:{name}",
                    "transformer",
                    "policy",
                    args.batch,
                    dt,
                )
            )

    jt = [r for r in rows if r[0].startswith("jax") and r[2] == "transformer" and r[3] == "policy"]
    tt = [r for r in rows if r[0].startswith("torch")]
    if jt and tt:
        print(f"jax / torch (transformer policy step): {tt[0][5] / jt[0][5]:.2f}x")
    if torch_note:
        print(torch_note)
    return 0


if __name__ == "__main__":
    sys.exit(main())
