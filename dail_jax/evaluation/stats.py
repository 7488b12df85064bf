"""Small statistics used when scoring policies: intervals for success rates and
paired comparisons on the same initial positions."""

from __future__ import annotations

import math

import numpy as np

_Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = _Z95):
    """Wilson score interval for a binomial proportion (well behaved at 0 and n)."""
    if n <= 0:
        return (float("nan"), float("nan"))
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, {n}], got {successes}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired_difference(a, b, z: float = _Z95):
    """Difference of success rates of two policies scored on the same episodes.

    Newcombe's (1998, method 10) interval for paired proportions, built from
    the Wilson intervals of each rate and the phi correlation of the pairs.

    Args:
      a, b: boolean arrays (n,), success of policy A and B on episode i.
    Returns:
      dict with ``diff`` (rate_a − rate_b), ``ci95``, and the discordant
      counts ``a_only`` / ``b_only``.
    """
    a = np.asarray(a, bool)
    b = np.asarray(b, bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(
            f"paired outcomes must be two equal 1-d arrays; got {a.shape} and {b.shape}"
        )
    n = a.size
    if n == 0:
        return {"diff": float("nan"), "ci95": [float("nan")] * 2, "a_only": 0, "b_only": 0}
    both = int(np.sum(a & b))
    a_only = int(np.sum(a & ~b))
    b_only = int(np.sum(~a & b))
    neither = n - both - a_only - b_only
    pa, pb = (both + a_only) / n, (both + b_only) / n
    la, ua = wilson_interval(both + a_only, n, z)
    lb, ub = wilson_interval(both + b_only, n, z)
    denom = (both + a_only) * (neither + b_only) * (both + b_only) * (neither + a_only)
    phi = 0.0
    if denom > 0:
        phi = (both * neither - a_only * b_only) / math.sqrt(denom)
        # Newcombe truncates the numerator at zero when the pairs are concordant
        # enough to give a negative product; keep phi within [-1, 1].
        phi = max(-1.0, min(1.0, phi))
    d = pa - pb
    dl = math.sqrt(max(0.0, (pa - la) ** 2 - 2 * phi * (pa - la) * (ub - pb) + (ub - pb) ** 2))
    du = math.sqrt(max(0.0, (ua - pa) ** 2 - 2 * phi * (ua - pa) * (pb - lb) + (pb - lb) ** 2))
    return {
        "diff": d,
        "ci95": [max(-1.0, d - dl), min(1.0, d + du)],
        "a_only": a_only,
        "b_only": b_only,
    }


def median_iqr(x):
    """Median and inter-quartile range, ignoring NaNs (failed worlds)."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"median": float("nan"), "iqr": [float("nan"), float("nan")], "n": 0}
    q1, med, q3 = np.percentile(x, [25, 50, 75])
    return {"median": float(med), "iqr": [float(q1), float(q3)], "n": int(x.size)}


def bootstrap_median_diff(a, b, num: int = 2000, seed: int = 0):
    """Paired bootstrap 95% interval of median(a) − median(b) over shared episodes."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if a.size == 0:
        return {"diff": float("nan"), "ci95": [float("nan")] * 2}
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.size, size=(num, a.size))
    diffs = np.median(a[idx], axis=1) - np.median(b[idx], axis=1)
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return {"diff": float(np.median(a) - np.median(b)), "ci95": [float(lo), float(hi)]}
