"""Losses: the gaze MDN negative log-likelihood and the policy loss of Zhang et al. 2018.

All functions return *per-sample* values (B,) so callers can mask padded
validation samples and average however they like.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

LOG_2PI = math.log(2.0 * math.pi)


def mdn_nll(mu, sigma, rho, log_p, target, sigma_min: float = 1e-4, rho_max: float = 1.0 - 1e-4):
    """-log sum_i p_i N(e; mu_i, Sigma_i), Sigma_i = [[sx^2, r sx sy], [r sx sy, sy^2]] (paper eq. 1).

    mu, sigma (B, N, 2); rho, log_p (B, N); target e (B, 2). Stable: sigma is
    floored, rho clipped strictly inside (-1, 1), and the mixture sum is a
    log-sum-exp over log p_i + log N_i, with

        log N = -log 2pi - log sx - log sy - 0.5 log(1 - r^2) - z / (2 (1 - r^2)),
        z = (dx/sx)^2 + (dy/sy)^2 - 2 r (dx/sx)(dy/sy).
    """
    sigma = jnp.maximum(sigma, sigma_min)
    rho = jnp.clip(rho, -rho_max, rho_max)
    d = (target[:, None, :] - mu) / sigma
    dx, dy = d[..., 0], d[..., 1]
    one_m_r2 = 1.0 - rho**2
    z = dx**2 + dy**2 - 2.0 * rho * dx * dy
    log_n = (
        -LOG_2PI
        - jnp.log(sigma[..., 0])
        - jnp.log(sigma[..., 1])
        - 0.5 * jnp.log(one_m_r2)
        - z / (2.0 * one_m_r2)
    )
    return -jax.scipy.special.logsumexp(log_p + log_n, axis=-1)


def policy_loss(pred, target, gripper_logit, gripper_target, weights, eps: float = 1e-7):
    """Zhang et al. 2018 behaviour-cloning loss, per sample.

    pred/target (B, D) actions (in the normalised action space during training);
    gripper_logit/gripper_target (B, G), targets in {0, 1}.

        l2  = ||pred - target||_2^2
        l1  = ||pred - target||_1
        ang = arccos(<pred, target> / (||pred|| ||target||))   (cosine clipped to +-(1 - eps))
        bce = sum_g BCE(sigmoid(logit_g), y_g)                 (from logits, stable)
        total = w.l2 l2 + w.l1 l1 + w.angular ang + w.gripper bce

    ``weights`` has fields l2, l1, angular, gripper (a ConfigDict or dict).
    Returns a dict of (B,) arrays: total, l2, l1, angular, bce.
    """
    w = weights
    diff = pred - target
    l2 = jnp.sum(diff**2, axis=-1)
    l1 = jnp.sum(jnp.abs(diff), axis=-1)
    # Norms with an epsilon inside the sqrt: finite gradients at a zero vector.
    pn = jnp.sqrt(jnp.sum(pred**2, axis=-1) + eps)
    tn = jnp.sqrt(jnp.sum(target**2, axis=-1) + eps)
    cos = jnp.sum(pred * target, axis=-1) / (pn * tn)
    ang = jnp.arccos(jnp.clip(cos, -1.0 + eps, 1.0 - eps))
    # BCE from logits: softplus(x) - y x = -[y log s(x) + (1 - y) log(1 - s(x))].
    bce = jnp.sum(jax.nn.softplus(gripper_logit) - gripper_target * gripper_logit, axis=-1)
    total = w["l2"] * l2 + w["l1"] * l1 + w["angular"] * ang + w["gripper"] * bce
    return {"total": total, "l2": l2, "l1": l1, "angular": ang, "bce": bce}
