"""The whole inference step as one pure function.

    global image + left/right arm states -> predicted gaze -> foveated crop -> policy

``make_infer(config)`` returns ``infer(params, image, left_state, right_state, norm)``
with ``params = {"gaze": ..., "policy": ...}`` (the train state's params) and
``norm`` the normalisation statistics stored in every checkpoint. Evaluation
rollouts, attention analysis and export all use this one function, and
training uses the same pieces (``foveate``, ``normalize_state``, the models'
``apply``), so there is no second implementation to drift.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dail_jax.models import get_model
from dail_jax.models.foveation import foveate
from dail_jax.models.gaze_mdn import select_gaze

# Indices of the gripper angles in the 22-d state [gaze 2, left 10, right 10].
LEFT_GRIPPER, RIGHT_GRIPPER = 11, 21
_STD_EPS = 1e-6


def _safe_std(std):
    std = jnp.asarray(std, jnp.float32)
    return jnp.where(std < _STD_EPS, 1.0, std)


def normalize_state(state, norm):
    return (state - norm["state_mean"]) / _safe_std(norm["state_std"])


def normalize_action(action, norm):
    return (action - norm["action_mean"]) / _safe_std(norm["action_std"])


def denormalize_action(action_n, norm):
    return action_n * _safe_std(norm["action_std"]) + norm["action_mean"]


def to_float_image(image):
    """uint8 [0, 255] -> float32 [0, 1]; float input is assumed to be in [0, 1] already."""
    if image.dtype == jnp.uint8:
        return image.astype(jnp.float32) / 255.0
    return image.astype(jnp.float32)


def gaze_inputs(state_n):
    """Gripper angles (normalised) for the gaze MDN, from the normalised 22-d state."""
    return state_n[:, jnp.array([LEFT_GRIPPER, RIGHT_GRIPPER])]


def make_infer(config, policy_name: str | None = None):
    """Returns the pure inference function for ``config`` (jit it at the call site)."""
    gaze_model = get_model("gaze_mdn", config)
    policy = get_model(policy_name or config.model.name, config)
    crop_size = int(config.model.crop_size)

    def infer(params, image, left_state, right_state, norm, return_attention=False, gaze=None):
        """image (B, H, W, 3) uint8 or [0, 1] float; left/right (B, 10) world-frame arm states;
        ``gaze`` (B, 2): crop there instead of at the MDN's prediction (the evaluator's
        ``gaze_source="true"`` diagnostic: is the gaze predictor the bottleneck?).

        Returns {"gaze" (B, 2) in [0, 1], "action" (B, 14) in physical units,
        "gripper_logit" (B, 2)[, "attention"], "mdn": the mixture}.
        """
        img = to_float_image(image)
        b = img.shape[0]
        zeros = jnp.zeros((b, 2), jnp.float32)
        # The MDN only sees the gripper angles; the gaze slots are filled after prediction.
        state0 = jnp.concatenate([zeros, left_state, right_state], axis=-1).astype(jnp.float32)
        # named scopes: a profile of a program that calls infer attributes its kernels to the
        # two networks (benchmarks/trace_step.py)
        with jax.named_scope("mdn"):
            mdn = gaze_model.apply(params["gaze"], img, gaze_inputs(normalize_state(state0, norm)))
        with jax.named_scope("crop_policy"):
            # The MDN mean may fall outside the image; the crop and the state use it clipped.
            gaze = jnp.clip(
                select_gaze(mdn) if gaze is None else jnp.asarray(gaze, jnp.float32), 0.0, 1.0
            )
            crop = foveate(img, gaze, crop_size)
            state = jnp.concatenate([gaze, left_state, right_state], axis=-1).astype(jnp.float32)
            out = policy.apply(
                params["policy"],
                crop,
                normalize_state(state, norm),
                return_attention=return_attention,
            )
        res = {
            "gaze": gaze,
            "action": denormalize_action(out["action"], norm),
            "gripper_logit": out["gripper_logit"],
            "mdn": mdn,
        }
        if return_attention:
            res["attention"] = out["attention"]
        return res

    return infer
