"""Losses against values worked out by hand (the arithmetic is in the comments)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dail_jax.training import losses

W = {"l2": 0.01, "l1": 1.0, "angular": 0.005, "gripper": 1.0}
# jit: eager op-by-op dispatch compiles every primitive separately (slow on CPU).
mdn_nll = jax.jit(losses.mdn_nll)
policy_loss = jax.jit(lambda p, t, g, y: losses.policy_loss(p, t, g, y, W))


def _mdn(mu, sigma, rho, p, target):
    mu = jnp.asarray(mu, jnp.float32)[None]
    sigma = jnp.asarray(sigma, jnp.float32)[None]
    rho = jnp.asarray(rho, jnp.float32)[None]
    log_p = jnp.log(jnp.asarray(p, jnp.float32))[None]
    return float(mdn_nll(mu, sigma, rho, log_p, jnp.asarray(target, jnp.float32)[None])[0])


def test_mdn_standard_normal_at_mean():
    # N = 1, mu = 0, sigma = (1, 1), rho = 0, e = 0:
    # N(e) = 1 / (2 pi)  ->  NLL = log(2 pi) = 1.8378770664
    assert _mdn([[0, 0]], [[1, 1]], [0], [1], [0, 0]) == pytest.approx(1.8378770664, abs=1e-5)


def test_mdn_correlated_offset():
    # mu = 0, sigma = (1, 1), rho = 0.5, e = (1, 0.5):
    # z = 1^2 + 0.5^2 - 2 * 0.5 * 1 * 0.5 = 0.75 ; 1 - rho^2 = 0.75
    # log N = -log 2pi - 0.5 log 0.75 - z / (2 * 0.75)
    #       = -1.8378771 + 0.1438410 - 0.5 = -2.1940361  ->  NLL = 2.1940361
    assert _mdn([[0, 0]], [[1, 1]], [0.5], [1], [1, 0.5]) == pytest.approx(2.1940361, abs=1e-5)


def test_mdn_scaled_sigmas():
    # sigma = (2, 0.5), rho = 0, e = mu: log N = -log 2pi - log 2 - log 0.5 = -log 2pi
    assert _mdn([[3, -1]], [[2, 0.5]], [0], [1], [3, -1]) == pytest.approx(1.8378771, abs=1e-5)
    # e = mu + (2, 0.5) (one sigma along each axis): z = 1 + 1 = 2 -> NLL = log 2pi + 1 = 2.8378771
    assert _mdn([[3, -1]], [[2, 0.5]], [0], [1], [5, -0.5]) == pytest.approx(2.8378771, abs=1e-5)


def test_mdn_mixture_weights():
    # Two components, p = (0.5, 0.5); the first sits on e (density 1/2pi), the
    # second is 10 sigma away in x and y (density e^-100 / 2pi, negligible):
    # NLL = -log(0.5 / 2pi) = log 2pi + log 2 = 1.8378771 + 0.6931472 = 2.5310243
    got = _mdn([[0, 0], [10, 10]], [[1, 1], [1, 1]], [0, 0], [0.5, 0.5], [0, 0])
    assert got == pytest.approx(2.5310243, abs=1e-5)


def test_mdn_matches_explicit_covariance():
    # Independent path: numpy density with the covariance matrix of paper eq. (1).
    rng = np.random.default_rng(0)
    b, n = 5, 8
    mu = rng.normal(size=(b, n, 2))
    sigma = rng.uniform(0.2, 1.5, size=(b, n, 2))
    rho = rng.uniform(-0.9, 0.9, size=(b, n))
    p = rng.dirichlet(np.ones(n), size=b)
    e = rng.normal(size=(b, 2))
    want = np.zeros(b)
    for i in range(b):
        tot = 0.0
        for k in range(n):
            sx, sy, r = sigma[i, k, 0], sigma[i, k, 1], rho[i, k]
            cov = np.array([[sx * sx, r * sx * sy], [r * sx * sy, sy * sy]])
            d = e[i] - mu[i, k]
            dens = np.exp(-0.5 * d @ np.linalg.inv(cov) @ d) / (
                2 * np.pi * np.sqrt(np.linalg.det(cov))
            )
            tot += p[i, k] * dens
        want[i] = -np.log(tot)
    got = mdn_nll(
        jnp.asarray(mu),
        jnp.asarray(sigma),
        jnp.asarray(rho),
        jnp.log(jnp.asarray(p)),
        jnp.asarray(e),
    )
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4)


def test_mdn_stable_at_extremes():
    # sigma -> 0, rho -> +-1, target far away: floor and clip keep value and gradient finite.
    mu = jnp.zeros((2, 3, 2))
    sigma = jnp.full((2, 3, 2), 1e-12)
    rho = jnp.array([[1.0, -1.0, 0.0], [1.0, 1.0, 1.0]])
    log_p = jnp.log(jnp.full((2, 3), 1 / 3))
    e = jnp.array([[5.0, -5.0], [0.0, 0.0]])
    f = lambda s, r: losses.mdn_nll(mu, s, r, log_p, e).sum()
    val, (gs, gr) = jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(sigma, rho)
    assert np.isfinite(float(val))
    assert np.all(np.isfinite(np.asarray(gs))) and np.all(np.isfinite(np.asarray(gr)))


def _pl(pred, target, logit, y):
    out = policy_loss(
        jnp.asarray([pred], jnp.float32),
        jnp.asarray([target], jnp.float32),
        jnp.asarray([logit], jnp.float32),
        jnp.asarray([y], jnp.float32),
    )
    return {k: float(v[0]) for k, v in out.items()}


def test_policy_loss_orthogonal():
    # pred (1, 0), target (0, 1): diff (1, -1) -> l2 = 1 + 1 = 2, l1 = 2;
    # cos = 0 -> angle = pi/2 = 1.5707963; gripper logit 0, y = 1: BCE = log 2 = 0.6931472
    # total = 0.01 * 2 + 1 * 2 + 0.005 * 1.5707963 + 0.6931472
    #       = 0.02 + 2 + 0.0078540 + 0.6931472 = 2.7210012
    out = _pl([1, 0], [0, 1], [0.0], [1.0])
    assert out["l2"] == pytest.approx(2.0)
    assert out["l1"] == pytest.approx(2.0)
    assert out["angular"] == pytest.approx(math.pi / 2, abs=1e-4)
    assert out["bce"] == pytest.approx(0.6931472, abs=1e-6)
    assert out["total"] == pytest.approx(2.7210012, abs=1e-5)


def test_policy_loss_parallel_and_opposite():
    # pred (1, 1), target (2, 2): diff (-1, -1): l2 = 2, l1 = 2; same direction -> angle ~ 0
    # (the cosine is clipped to 1 - 1e-7, so angle <= sqrt(2e-7) ~ 4.5e-4).
    out = _pl([1, 1], [2, 2], [0.0], [1.0])
    assert out["l2"] == pytest.approx(2.0) and out["l1"] == pytest.approx(2.0)
    assert out["angular"] < 1e-3
    # pred (1, 0), target (-1, 0): diff (2, 0): l2 = 4, l1 = 2; angle = pi (minus the clip)
    out = _pl([1, 0], [-1, 0], [0.0], [1.0])
    assert out["l2"] == pytest.approx(4.0) and out["l1"] == pytest.approx(2.0)
    assert out["angular"] == pytest.approx(math.pi, abs=1e-3)


def test_policy_loss_bce_two_grippers():
    # logits (2, -3), targets (0, 0): BCE = softplus(2) + softplus(-3)
    #   = log(1 + e^2) + log(1 + e^-3) = 2.1269280 + 0.0485874 = 2.1755154
    out = _pl([1, 0], [1, 0], [2.0, -3.0], [0.0, 0.0])
    assert out["bce"] == pytest.approx(2.1755154, abs=1e-5)
    # perfect action: l2 = l1 = 0, angle ~ 0 -> total ~ BCE
    assert out["total"] == pytest.approx(2.1755154, abs=1e-4)


def test_policy_loss_gradient_finite_at_zero():
    # A zero prediction has no direction; the epsilon keeps the angular gradient finite.
    g = jax.jit(
        jax.grad(
            lambda p: losses.policy_loss(
                p, jnp.ones((1, 14)), jnp.zeros((1, 2)), jnp.ones((1, 2)), W
            )["total"].sum()
        )
    )(jnp.zeros((1, 14)))
    assert np.all(np.isfinite(np.asarray(g)))
    # and it is a usable gradient, not a zeroed one: descent moves every output towards the target (1)
    assert np.all(np.asarray(g) < 0), g
