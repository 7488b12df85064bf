"""Print parameter counts of every model for every task config.

    python -m experiments.models [--config.model.crop_size=64 ...]

The baselines' hidden widths are solved so their counts match the
Transformer's (paper Sec. IV-B); the table shows the width and the ratio.
"""

from __future__ import annotations

import os
import sys

SPECS = [
    "pick.py",
    "box_push.py",
    "change_hands.py",
    "knot_tying.py:pick_up",
    "knot_tying.py:grasp",
    "knot_tying.py:pull_out",
    "knot_tying.py:release_and_pick",
]


def main(argv):
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return 0
    from dail_jax.training.config import ConfigError, load_config, set_override
    from dail_jax.models import POLICY_NAMES, count_model_params, resolved_hidden

    overrides = []
    for a in argv:
        if not a.startswith("--config.") or "=" not in a:
            raise ConfigError(
                f"unexpected argument {a!r}; only --config.KEY=VALUE overrides are accepted"
            )
        k, v = a[len("--config.") :].split("=", 1)
        overrides.append((k, v))
    rows = []
    for spec in SPECS:
        cfg = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs", spec))
        for k, v in overrides:
            set_override(cfg, k, v)
        t = count_model_params("transformer", cfg)
        for name in POLICY_NAMES:
            n = count_model_params(name, cfg)
            width = cfg.model.mlp_hidden if name == "transformer" else resolved_hidden(name, cfg)
            rows.append((cfg.dataset.name, name, width, n, n / t))
        rows.append(
            (
                cfg.dataset.name,
                "gaze_mdn",
                cfg.gaze.hidden,
                count_model_params("gaze_mdn", cfg),
                None,
            )
        )
    print(f"{'dataset':<28} {'model':<13} {'hidden':>6} {'params':>10} {'vs transformer':>15}")
    for ds, name, width, n, r in rows:
        rs = f"{r:.4f}" if r is not None else "-"
        print(f"{ds:<28} {name:<13} {width:>6} {n:>10,} {rs:>15}")
    return 0


if __name__ == "__main__":
    from dail_jax.training.config import main_guard

    sys.exit(main_guard(main))
