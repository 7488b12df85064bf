"""Export a trained checkpoint to a self-contained deployment artifact (docs/EXPORT.md).

    python -m experiments.export --checkpoint runs/pick/transformer --format stablehlo --out exports/pick_transformer/
    python -m experiments.export --checkpoint runs/pick/transformer --format onnx --out exports/pick_transformer_onnx/

The artifact holds the whole inference step (image + arm states -> gaze, action,
gripper logit[, attention rollout]) with the weights baked in, a metadata.json
and the payload's sha256; it is checked against the in-framework model before it
is written. Load it with ``dail_jax.deploy.Policy.load(out)``.
A bad argument or checkpoint prints one line and exits 2; so does an --out that is not a previous
artifact (pass --force to replace it).
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    from dail_jax.runtime import guard

    return guard(_main, argv)


def _main(argv) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.export", description=__doc__.splitlines()[0]
    )
    p.add_argument(
        "--checkpoint",
        required=True,
        help="training run directory (the --workdir of experiments.train)",
    )
    p.add_argument(
        "--out",
        required=True,
        help="artifact directory to write (replaces only a previous artifact unless --force)",
    )
    p.add_argument(
        "--format",
        default="stablehlo",
        choices=("stablehlo", "onnx"),
        help="stablehlo: jax.export, lowered for cpu+cuda; onnx: jax2onnx, checked with onnxruntime",
    )
    p.add_argument(
        "--which",
        default="best",
        choices=("best", "latest"),
        help="checkpoint to export (default best)",
    )
    p.add_argument(
        "--attention",
        action="store_true",
        help="also output the attention rollout (transformer only)",
    )
    p.add_argument(
        "--platforms", default="cpu,cuda", help="stablehlo lowering platforms (default cpu,cuda)"
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=1e-4,
        help="max |artifact - infer| accepted by the export-time check (default 1e-4)",
    )
    p.add_argument(
        "--force", action="store_true", help="replace --out even if it is not a previous artifact"
    )
    args = p.parse_args(argv)

    from tqdm import tqdm

    from dail_jax.deploy import runtime as deploy
    from dail_jax.deploy.export import check_out, export_policy, load_checkpoint

    # a refused --out or a bad checkpoint: one line from the guard (dail_jax.runtime), exit 2, before
    # the progress bar is drawn
    check_out(args.out, args.force)
    cfg, params, norm, source = load_checkpoint(args.checkpoint, args.which)
    bar = tqdm(total=3, desc=f"export {args.format}", unit="stage", dynamic_ncols=True)
    started = []

    def progress(stage):  # called as each stage starts: serialize, check, write
        if started:
            bar.update(1)
        started.append(stage)
        bar.set_postfix_str(stage)

    try:  # a failed numerical check: one line from the guard, exit 2, nothing written
        meta = export_policy(
            cfg,
            params,
            norm,
            args.out,
            args.format,
            attention=args.attention,
            source=source,
            tolerance=args.tolerance,
            force=args.force,
            platforms=tuple(x for x in args.platforms.split(",") if x),
            progress=progress,
        )
        bar.update(1)
    finally:
        bar.close()
    print(f"wrote {args.out}: {deploy.describe(meta)}")
    chk = meta["check"]
    print(
        "max |artifact - infer| on random inputs (batch 1, 7), end to end: "
        + ", ".join(f"{k} {v:.2g}" for k, v in chk["max_abs_err"].items())
        + "; at the artifact's gaze: "
        + ", ".join(f"{k} {v:.2g}" for k, v in chk["max_abs_err_at_artifact_gaze"].items())
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
