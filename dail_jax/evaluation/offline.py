"""Open-loop errors of a checkpoint on its dataset's frames (docs/TRAINING.md, "Open-loop fit").

Closed-loop success and open-loop error answer different questions: a policy can fit the
validation frames well and still fail closed loop (its small errors take it to states the
demonstrations never visited: compounding error), or fit them badly (under-fitting, or a gaze
predictor too imprecise to crop at the object). ``open_loop`` measures, per split, what the
training loss hides:

* the gaze MDN's error against the recorded gaze, in pixels of the global image;
* the policy's action error per dimension in physical units (mm, mrad, deg), with the crop at
  the recorded gaze (as trained) and at the MDN's predicted gaze (as deployed);
* the gripper-close accuracy;
* the same error for the "mean action" predictor (the training split's mean), the floor a
  policy has to beat to have learnt anything.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dail_jax.models import get_model
from dail_jax.models.foveation import foveate
from dail_jax.models.gaze_mdn import select_gaze
from dail_jax.models.pipeline import (
    denormalize_action,
    gaze_inputs,
    normalize_state,
    to_float_image,
)

# physical unit per action dimension: position m -> mm, angles rad -> mrad, gripper deg
UNITS = (("mm", 1e3),) * 3 + (("mrad", 1e3),) * 3 + (("deg", 1.0),)


def _predict_fn(cfg):
    gaze_model = get_model("gaze_mdn", cfg)
    policy = get_model(cfg.model.name, cfg)
    crop = int(cfg.model.crop_size)

    @jax.jit
    def predict(params, norm, batch):
        img = to_float_image(batch["image"])
        state_n = normalize_state(batch["state"], norm)
        mdn = gaze_model.apply(params["gaze"], img, gaze_inputs(state_n))
        g_pred = jnp.clip(select_gaze(mdn), 0.0, 1.0)
        out = {"gaze": g_pred}
        for name, g in (("true", batch["gaze"]), ("pred", g_pred)):
            st = normalize_state(batch["state"].at[:, :2].set(g), norm)
            o = policy.apply(params["policy"], foveate(img, g, crop), st, train=False)
            out[f"action_{name}"] = denormalize_action(o["action"], norm)
            out[f"close_{name}"] = (o["gripper_logit"] > 0).astype(jnp.float32)
        return out

    return predict


def open_loop(
    ckpt: dict, data, split: str = "val", max_frames: int = 2048, batch_size: int = 128
) -> dict:
    """Errors of checkpoint ``ckpt`` (``inputs.load_checkpoint``) on up to ``max_frames`` evenly spaced
    frames of ``data`` (``train_data.TrainData`` of the checkpoint's config). Returns a dict of
    numbers (see the module docstring); action errors are mean absolute errors per dimension."""
    cfg = ckpt["config"]
    sp = getattr(data, split)
    n = int(sp.num_steps)
    if n == 0:
        raise ValueError(f"the {split} split is empty")
    rows = np.unique(np.linspace(0, n - 1, min(n, int(max_frames))).round().astype(np.int64))
    predict = _predict_fn(cfg)
    norm = {k: jnp.asarray(v) for k, v in ckpt["norm"].items()}
    acc = {
        k: [] for k in ("gaze_err", "err_true", "err_pred", "err_mean", "close_true", "close_pred")
    }
    mean_action = np.asarray(ckpt["norm"]["action_mean"], np.float32)
    for start in range(0, len(rows), batch_size):
        b = sp.gather(rows[start : start + batch_size])
        o = jax.device_get(predict(ckpt["params"], norm, b))
        size = np.array(b["image"].shape[2:0:-1], np.float32)  # (W, H)
        acc["gaze_err"].append(np.linalg.norm((o["gaze"] - b["gaze"]) * size, axis=-1))
        acc["err_true"].append(np.abs(o["action_true"] - b["action"]))
        acc["err_pred"].append(np.abs(o["action_pred"] - b["action"]))
        acc["err_mean"].append(np.abs(mean_action[None] - b["action"]))
        acc["close_true"].append(o["close_true"] == b["gripper_close"])
        acc["close_pred"].append(o["close_pred"] == b["gripper_close"])
    cat = {k: np.concatenate(v) for k, v in acc.items()}
    scale = np.array([u[1] for u in UNITS] * 2, np.float32)
    std = np.asarray(ckpt["norm"]["action_std"], np.float32)
    res = {
        "split": split,
        "frames": int(len(rows)),
        "gaze_err_px_mean": float(cat["gaze_err"].mean()),
        "gaze_err_px_median": float(np.median(cat["gaze_err"])),
        "gaze_err_px_p90": float(np.percentile(cat["gaze_err"], 90)),
        "image_size": int(cfg.dataset.image_size),
    }
    for k in ("true", "pred", "mean"):
        e = cat[f"err_{k}"]
        res[f"action_mae_{k}"] = [float(x) for x in (e.mean(0) * scale)]
        res[f"action_nmae_{k}"] = float(
            (e / std).mean()
        )  # in units of the label's std, all dimensions
    for k in ("true", "pred"):
        res[f"close_acc_{k}"] = float(cat[f"close_{k}"].mean())
    res["units"] = [u[0] for u in UNITS] * 2
    return res


def format_open_loop(res: dict) -> list[str]:
    """Readable lines of ``open_loop``'s result."""
    pos = lambda v: "/".join(f"{x:.1f}" for x in (v[0:3] + v[7:10]))
    out = [
        f"{res['split']} frames: {res['frames']}",
        f"gaze MDN error: mean {res['gaze_err_px_mean']:.2f} px, median {res['gaze_err_px_median']:.2f} px, "
        f"p90 {res['gaze_err_px_p90']:.2f} px (image {res['image_size']} px)",
        f"action error (|a - a_label| / label std, all dims): crop at true gaze {res['action_nmae_true']:.3f}, "
        f"at predicted gaze {res['action_nmae_pred']:.3f}, mean-action floor {res['action_nmae_mean']:.3f}",
        f"position error mm (left dx/dy/dz, right dx/dy/dz): true gaze {pos(res['action_mae_true'])}; "
        f"predicted {pos(res['action_mae_pred'])}; floor {pos(res['action_mae_mean'])}",
        f"gripper-close accuracy: true gaze {100 * res['close_acc_true']:.1f}%, predicted {100 * res['close_acc_pred']:.1f}%",
    ]
    return out
