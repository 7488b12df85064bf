"""Attention rollout (Abnar & Zuidema 2020) and the paper's per-input-domain sums.

Token order everywhere (23 tokens): 0 = foveated image; 1-2 = gaze x, y;
3-12 = left arm state (10); 13-22 = right arm state (10).

Layout: attention weights are ``A[..., query, key]`` (rows are queries and sum
to 1), which is what ``softmax(QK^T)`` gives. The paper writes "columns
represent queries and rows represent values" and then sums ``A_{i1}`` over i;
taken literally with rows that sum to one that sum would be constant, so we
read its W^Image as the attention *received* by the image token from all
queries — the column sum of the standard (query-row) matrix. The same holds
for W^Gaze, W^Left and W^Right over their token groups.
"""

from __future__ import annotations

import numpy as np

NUM_TOKENS = 23
DOMAINS = {
    "image": slice(0, 1),
    "gaze": slice(1, 3),
    "left": slice(3, 13),
    "right": slice(13, 23),
}


def rollout(attentions):
    """Rollout of a stack of attention maps.

    Args:
      attentions: array ``(layers, ..., heads, T, T)`` — every layer's weights
        with heads kept, as returned by the Transformer policy.

    Returns:
      ``(..., T, T)``: per layer the heads are averaged, the identity is added
      for the residual path, rows are renormalised, and the layers are
      multiplied from the first to the last (``R = Â_L ··· Â_2 Â_1``), so row
      ``q`` of the result is how much each input token flows into output ``q``.
    """
    a = np.asarray(attentions, dtype=np.float64)
    if a.ndim < 4 or a.shape[-1] != a.shape[-2]:
        raise ValueError(f"attentions must be (layers, ..., heads, T, T); got shape {a.shape}")
    a = a.mean(axis=-3)
    eye = np.eye(a.shape[-1])
    a = a + eye
    a = a / a.sum(axis=-1, keepdims=True)
    result = a[0]
    for layer in a[1:]:
        result = layer @ result
    return result


def domain_weights(rollout_map):
    """W^Image, W^Gaze, W^Left, W^Right: column sums over each token group.

    Args:
      rollout_map: ``(..., 23, 23)`` rollout (query rows).
    Returns:
      dict of domain name -> ``(...)`` array.
    """
    r = np.asarray(rollout_map)
    if r.shape[-2:] != (NUM_TOKENS, NUM_TOKENS):
        raise ValueError(f"rollout map must end in (23, 23); got shape {r.shape}")
    received = r.sum(axis=-2)  # attention each key token receives from all queries
    return {name: received[..., s].sum(axis=-1) for name, s in DOMAINS.items()}


def znormalise(series, eps=1e-8):
    """z-normalise one episode's series over its own time steps (axis 0)."""
    s = np.asarray(series, dtype=np.float64)
    return (s - s.mean(axis=0)) / (s.std(axis=0) + eps)


def resample(series, length=100):
    """Linearly interpolate a time series (axis 0) to ``length`` points."""
    s = np.asarray(series, dtype=np.float64)
    if s.shape[0] == 1:
        return np.repeat(s, length, axis=0)
    src = np.linspace(0.0, 1.0, s.shape[0])
    dst = np.linspace(0.0, 1.0, length)
    flat = s.reshape(s.shape[0], -1)
    out = np.stack([np.interp(dst, src, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    return out.reshape((length,) + s.shape[1:])


def episode_domain_series(attentions_per_step):
    """Per-step domain weights of one episode, each z-normalised over the episode.

    Args:
      attentions_per_step: ``(T, layers, heads, 23, 23)``.
    Returns:
      dict domain -> ``(T,)`` z-normalised series.
    """
    a = np.asarray(attentions_per_step)
    # (T, layers, heads, 23, 23) -> (layers, T, heads, 23, 23) for rollout.
    maps = rollout(np.moveaxis(a, 1, 0))
    return {k: znormalise(v) for k, v in domain_weights(maps).items()}


def aggregate_by_subtask(series, labels, subtask_names):
    """Mean of each domain's (normalised) series over the steps of each subtask.

    Args:
      series: list over episodes of dict domain -> (T,) arrays.
      labels: list over episodes of (T,) integer subtask labels (−1 ignored).
      subtask_names: names indexed by label.
    Returns:
      ``{subtask: {domain: {"mean": m, "sem": s, "steps": n}}}``.
    """
    out = {}
    for idx, name in enumerate(subtask_names):
        out[name] = {}
        for domain in DOMAINS:
            vals = np.concatenate(
                [np.asarray(s[domain])[np.asarray(l) == idx] for s, l in zip(series, labels)]
                or [np.zeros(0)]
            )
            n = int(vals.size)
            out[name][domain] = {
                "mean": float(vals.mean()) if n else float("nan"),
                "sem": float(vals.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
                "steps": n,
            }
    return out
