"""Human-readable summary of a demonstration file (behind `experiments.dataset_info`)."""

from __future__ import annotations

import os

import numpy as np

from dail_jax.data.episode import NO_SUBTASK
from dail_jax.data.hdf5 import Dataset


ARMS = ("left", "right")


def _arm_pose(state: np.ndarray, arm: int):
    """(T, 3) position (m) and (T, 3) unwrapped Euler angles (rad) of one arm from the 22-d state
    (gaze 2, then per arm: position 3, cos/sin of 3 Euler angles, gripper)."""
    o = 2 + 10 * arm
    pos = state[:, o : o + 3]
    cs = state[:, o + 3 : o + 9].reshape(-1, 3, 2)
    return pos, np.unwrap(np.arctan2(cs[..., 1], cs[..., 0]), axis=0)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def arm_motion(ds: Dataset) -> list[dict]:
    """Per subtask and arm, how much the arm moves: the std over time within each episode's
    stretch of that subtask (mean over episodes), and the std between episodes of its mean pose.
    The arm that is not working should move (the idle arm's distraction, docs/TASKS.md)."""
    rows = []
    segs = {}  # (subtask, arm) -> list of (pos, euler)
    for i in range(ds.num_episodes):
        ld = ds.lowdim(i)
        for k in np.unique(ld["subtask"]):
            if k == NO_SUBTASK:
                continue
            sel = ld["subtask"] == k
            if sel.sum() < 2:
                continue
            for a in range(2):
                segs.setdefault((int(k), a), []).append(_arm_pose(ld["state"][sel], a))
    norm = lambda v: float(np.sqrt(np.sum(v)))
    for (k, a), got in sorted(segs.items()):
        rows.append(
            {
                "subtask": ds.meta.subtask_names[k],
                "arm": ARMS[a],
                "episodes": len(got),
                "pos_cm_time": 100 * float(np.mean([norm(p.var(0)) for p, _ in got])),
                "rot_deg_time": float(np.degrees(np.mean([norm(e.var(0)) for _, e in got]))),
                "pos_cm_between": 100 * norm(np.var([p.mean(0) for p, _ in got], axis=0)),
                "rot_deg_between": float(
                    np.degrees(
                        norm(
                            np.var(
                                _wrap(np.stack([e.mean(0) for _, e in got]) - got[0][1].mean(0)),
                                axis=0,
                            )
                        )
                    )
                ),
            }
        )
    return rows


def summarize(ds: Dataset, *, image_sample: int = 256, seed: int = 0) -> dict:
    """Counts, per-subtask share of steps and success, image mean/std per channel over a random frame sample."""
    n, steps = ds.num_episodes, ds.total_steps
    names = list(ds.meta.subtask_names)
    labels = (
        np.concatenate([ds.lowdim(i)["subtask"] for i in range(n)]) if n else np.zeros(0, np.int8)
    )
    succ = (
        np.stack([ds.episode_attrs(i)["success"] for i in range(n)])
        if n
        else np.zeros((0, len(names)), bool)
    )
    subtasks = []
    for k, name in enumerate(names + ["(none)"]):
        lab = NO_SUBTASK if k == len(names) else k
        share = float((labels == lab).mean()) if steps else 0.0
        rate = float(succ[:, k].mean()) if (k < len(names) and n) else float("nan")
        n_rec = (
            sum(1 for i in range(n) if ds.episode_attrs(i)["subtask_name"] == name)
            if k < len(names)
            else 0
        )
        subtasks.append(
            {"name": name, "step_share": share, "success_rate": rate, "episodes_recorded": n_rec}
        )
    # Image stats over a seeded sample of frames (reads only those frames).
    rng = np.random.default_rng(seed)
    m = min(image_sample, steps)
    mean = std = np.full(3, np.nan)
    if m:
        flat = rng.choice(steps, size=m, replace=False)
        offsets = np.concatenate([[0], np.cumsum(ds.episode_lengths)])
        ep = np.searchsorted(offsets, flat, side="right") - 1
        px = [ds.images(int(e), flat[ep == e] - offsets[e]).reshape(-1, 3) for e in np.unique(ep)]
        px = np.concatenate(px).astype(np.float64) / 255.0
        mean, std = px.mean(0), px.std(0)
    lengths = ds.episode_lengths
    # Steps where what ran differs from the label (injected noise), over the episodes that store it.
    rec = ds.executed_action_recorded
    perturbed = [
        np.any(ds.executed_action(i) != ds.lowdim(i)["action"], axis=1) for i in np.flatnonzero(rec)
    ]
    return {
        "path": ds.path,
        "task": ds.meta.task,
        "episodes": n,
        "total_steps": steps,
        "minutes": steps / ds.meta.control_hz / 60.0,
        "control_hz": ds.meta.control_hz,
        "length_min": int(lengths.min()) if n else 0,
        "length_mean": float(lengths.mean()) if n else 0.0,
        "length_max": int(lengths.max()) if n else 0,
        "success_all_rate": float(np.mean([ds.episode_attrs(i)["success_all"] for i in range(n)]))
        if n
        else float("nan"),
        "subtasks": subtasks,
        "image_size": list(ds.meta.image_size),
        "image_sample": m,
        "image_mean": [float(v) for v in mean],
        "image_std": [float(v) for v in std],
        "file_bytes": os.path.getsize(ds.path),
        "seed": ds.meta.seed,
        "created_utc": ds.meta.created_utc,
        "dail_jax_version": ds.meta.dail_jax_version,
        "executed_action_episodes": int(rec.sum()),
        "perturbed_step_share": float(np.concatenate(perturbed).mean())
        if perturbed
        else float("nan"),
        "arm_motion": arm_motion(ds),
    }


def _executed_line(s: dict) -> str:
    k, n = s["executed_action_episodes"], s["episodes"]
    if k == 0:
        return "not stored (file predates it): read as equal to the labels"
    share = s["perturbed_step_share"]
    return f"stored in {k}/{n} episodes; {100 * share:.1f} % of their steps differ from the label (noise)"


def format_summary(s: dict) -> str:
    mb = s["file_bytes"] / 2**20
    lines = [
        f"{s['path']}",
        f"  task            {s['task']}",
        f"  episodes        {s['episodes']}",
        f"  total steps     {s['total_steps']}  (length min/mean/max {s['length_min']}/{s['length_mean']:.1f}/{s['length_max']})",
        f"  duration        {s['minutes']:.1f} min at {s['control_hz']:g} Hz",
        f"  overall success {100 * s['success_all_rate']:.1f} %",
        f"  image size      {s['image_size'][0]}x{s['image_size'][1]}",
        f"  file size       {mb:.1f} MiB ({s['file_bytes'] / max(s['total_steps'], 1) / 1024:.1f} KiB/step)",
        f"  seed            {s['seed']}   created {s['created_utc'] or '-'}   dail_jax {s['dail_jax_version']}",
        f"  executed action {_executed_line(s)}",
        "",
        f"  {'subtask':<20} {'share of steps':>14} {'success':>9} {'recorded eps':>13}",
    ]
    for t in s["subtasks"]:
        rate = "-" if t["success_rate"] != t["success_rate"] else f"{100 * t['success_rate']:.1f} %"
        lines.append(
            f"  {t['name']:<20} {100 * t['step_share']:>12.1f} % {rate:>9} {t['episodes_recorded']:>13}"
        )
    if s.get("arm_motion"):
        lines += [
            "",
            "  arm motion per subtask: std over time within an episode (mean over episodes) | between episodes",
            f"  {'subtask':<20} {'arm':<6} {'position':>9} {'orient.':>8}   {'position':>9} {'orient.':>8}",
        ]
        for r in s["arm_motion"]:
            lines.append(
                f"  {r['subtask']:<20} {r['arm']:<6} {r['pos_cm_time']:>6.2f} cm {r['rot_deg_time']:>6.2f}°"
                f"   {r['pos_cm_between']:>6.2f} cm {r['rot_deg_between']:>6.2f}°"
            )
    lines += [
        "",
        f"  image stats over {s['image_sample']} frames (RGB in [0, 1])",
        f"  {'':<8} {'R':>7} {'G':>7} {'B':>7}",
        "  mean     " + " ".join(f"{v:7.3f}" for v in s["image_mean"]),
        "  std      " + " ".join(f"{v:7.3f}" for v in s["image_std"]),
    ]
    return "\n".join(lines)
