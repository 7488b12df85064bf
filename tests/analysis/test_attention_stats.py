"""Attention rollout and interval statistics against values worked out by hand."""

import numpy as np
import pytest

from dail_jax.analysis import rollout as attention
from dail_jax.evaluation import stats


def test_rollout_two_layers_by_hand():
    # Layer 1, two heads whose mean is A1 = [[1, 0], [.5, .5]].
    l1 = np.array([[[1.0, 0.0], [1.0, 0.0]], [[1.0, 0.0], [0.0, 1.0]]])
    # Layer 2, one head repeated: A2 = [[.5, .5], [0, 1]].
    a2 = np.array([[0.5, 0.5], [0.0, 1.0]])
    l2 = np.stack([a2, a2])
    # Â1 = (A1 + I)/2 = [[1, 0], [.25, .75]]; Â2 = [[.75, .25], [0, 1]];
    # R = Â2 Â1 = [[.75 + .0625, .1875], [.25, .75]].
    r = attention.rollout(np.stack([l1, l2]))
    np.testing.assert_allclose(r, [[0.8125, 0.1875], [0.25, 0.75]], atol=1e-12)
    np.testing.assert_allclose(r.sum(-1), 1.0)


def test_rollout_batched_matches_per_item():
    rng = np.random.default_rng(0)
    a = rng.random((3, 5, 4, 23, 23))
    a /= a.sum(-1, keepdims=True)
    r = attention.rollout(a)
    assert r.shape == (5, 23, 23)
    np.testing.assert_allclose(r[2], attention.rollout(a[:, 2]))


def test_domain_weights_by_hand():
    uniform = np.full((23, 23), 1.0 / 23)
    w = attention.domain_weights(uniform)
    # Each token receives 23 * (1/23) = 1 from all queries.
    assert w == pytest.approx({"image": 1.0, "gaze": 2.0, "left": 10.0, "right": 10.0})
    only_right_wrist = np.zeros((23, 23))
    only_right_wrist[:, 22] = 1.0
    w = attention.domain_weights(only_right_wrist)
    assert w == pytest.approx({"image": 0.0, "gaze": 0.0, "left": 0.0, "right": 23.0})


def test_znormalise_resample_and_aggregate():
    z = attention.znormalise([1.0, 2.0, 3.0])
    np.testing.assert_allclose(z, [-1.2247449, 0.0, 1.2247449], atol=1e-6)
    np.testing.assert_allclose(attention.resample([0.0, 10.0], 11), np.arange(11.0))
    series = [{d: np.array([1.0, 2.0, 3.0, 4.0]) for d in attention.DOMAINS}]
    agg = attention.aggregate_by_subtask(series, [np.array([0, 0, 1, -1])], ["apple", "orange"])
    assert agg["apple"]["left"]["mean"] == pytest.approx(1.5)
    assert agg["orange"]["left"]["steps"] == 1


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="23, 23"):
        attention.domain_weights(np.zeros((22, 22)))
    with pytest.raises(ValueError, match="layers"):
        attention.rollout(np.zeros((23, 23)))


def test_wilson_interval_by_hand():
    # 0/10: upper = z²/(n+z²) = 3.8415/13.8415.
    lo, hi = stats.wilson_interval(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-12)
    assert hi == pytest.approx(3.841459 / 13.841459, rel=1e-5)
    # 5/10: symmetric about 0.5, half width z*sqrt(.025 + z²/400)/(1 + z²/10) = 0.26340.
    lo, hi = stats.wilson_interval(5, 10)
    assert (lo, hi) == pytest.approx((0.2365931, 0.7634069), abs=1e-6)
    with pytest.raises(ValueError):
        stats.wilson_interval(11, 10)


def test_paired_difference():
    a = np.array([1, 1, 1, 1, 0, 0, 1, 1], bool)
    b = np.array([1, 0, 1, 0, 0, 0, 1, 0], bool)
    d = stats.paired_difference(a, b)
    assert d["diff"] == pytest.approx(6 / 8 - 3 / 8)
    assert (d["a_only"], d["b_only"]) == (3, 0)
    lo, hi = d["ci95"]
    assert lo < d["diff"] < hi and -1 <= lo and hi <= 1
    m = stats.paired_difference(b, a)
    assert m["diff"] == pytest.approx(-d["diff"])
    assert m["ci95"] == pytest.approx([-hi, -lo])
    same = stats.paired_difference(a, a)
    assert same["diff"] == 0 and same["ci95"][0] <= 0 <= same["ci95"][1]


def test_median_iqr_ignores_nan():
    r = stats.median_iqr([1.0, 2.0, 3.0, 4.0, 5.0, np.nan])
    assert r == {"median": 3.0, "iqr": [2.0, 4.0], "n": 5}
