"""Dataset format, writer, reader, loader, stats and LeRobot interop, on tiny synthetic episodes (16x16)."""

import glob
import hashlib
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from dail_jax.data import (
    BATCH_KEYS,
    BatchLoader,
    DatasetError,
    DatasetMeta,
    DatasetWriter,
    Episode,
    compute_stats,
    open_dataset,
    split_episodes,
    write_dataset,
)
from dail_jax.data.stats import NormStats

from _helpers import ROOT

H = W = 16
NAMES = ("apple", "orange")


def smooth_images(rng, T):
    """Low-frequency colour patterns: realistic enough for H.264 to keep them close."""
    y, x = np.mgrid[0:H, 0:W] / H
    c = rng.uniform(size=(T, 1, 1, 3))
    v = 0.5 + 0.4 * np.sin(2 * np.pi * (x[None, ..., None] * c + y[None, ..., None] * (1 - c)))
    return (255 * v).astype(np.uint8)


def make_episode(rng, T, subtask_name=""):
    action = rng.normal(scale=0.01, size=(T, 14))
    noisy = rng.uniform(size=(T, 1)) < 0.5  # noise injection on about half of the steps
    return Episode(
        images=smooth_images(rng, T),
        state=rng.normal(size=(T, 22)),
        gaze=rng.uniform(size=(T, 2)),
        action=action,
        gripper_close=rng.integers(0, 2, (T, 2)),
        subtask=rng.integers(-1, len(NAMES), T),
        success=rng.integers(0, 2, len(NAMES)).astype(bool),
        seed=int(rng.integers(1 << 30)),
        initial_qpos=rng.normal(size=23),
        initial_qvel=rng.normal(size=21),
        subtask_name=subtask_name,
        executed_action=action + noisy * rng.normal(scale=0.005, size=(T, 14)),
    )


META = DatasetMeta(
    task="pick", subtask_names=NAMES, image_size=(H, W), seed=7, config={"num": 20, "b": [1, 2]}
)


@pytest.fixture(scope="module")
def episodes():
    rng = np.random.default_rng(0)
    return [make_episode(rng, int(rng.integers(3, 15))) for _ in range(20)]


@pytest.fixture(scope="module")
def h5file(tmp_path_factory, episodes):
    path = str(tmp_path_factory.mktemp("data") / "demo.h5")
    write_dataset(path, META, episodes, timestamp=False)
    return path


def _copy(src, tmp_path, name="copy.h5"):
    dst = str(tmp_path / name)
    shutil.copy(src, dst)
    return dst


def _replace_dataset(path, episode, name, make):
    """Swap dataset ``name`` of an episode for ``make(T, old_array)`` (corrupting a copy on purpose)."""
    with h5py.File(path, "a") as f:
        g = f[f"episodes/{episode:06d}"]
        old = g[name][()]
        del g[name]
        g.create_dataset(name, data=make(int(g.attrs["length"]), old))


def _one_line_error(fn, *must_contain):
    with pytest.raises(DatasetError) as ei:
        fn()
    msg = str(ei.value)
    assert "\n" not in msg
    for s in must_contain:
        assert s in msg, f"{s!r} not in {msg!r}"
    return msg


# -- writer / reader ----------------------------------------------------------------------------


def test_round_trip_exact(h5file, episodes):
    with open_dataset(h5file, check_images=True) as ds:
        assert ds.meta == META
        assert ds.num_episodes == len(episodes)
        assert ds.total_steps == sum(e.length for e in episodes)
        for i, ref in enumerate(episodes):
            got = ds.episode(i)
            for k in (
                "images",
                "state",
                "gaze",
                "action",
                "executed_action",
                "gripper_close",
                "subtask",
                "success",
                "initial_qpos",
                "initial_qvel",
            ):
                a, b = getattr(got, k), getattr(ref, k)
                assert a.dtype == b.dtype and np.array_equal(a, b), k
            assert (got.seed, got.success_all, got.subtask_name) == (
                ref.seed,
                ref.success_all,
                ref.subtask_name,
            )
            assert np.array_equal(ds.executed_action(i), ref.executed_action)
        assert ds.executed_action_recorded.tolist() == [True] * len(episodes)
        # the fixture perturbs some steps: labels and what ran are told apart, not silently equal
        assert any(
            np.any(ds.executed_action(i) != ds.lowdim(i)["action"]) for i in range(ds.num_episodes)
        )
        f = h5py.File(h5file, "r")
        assert f["episodes/000000/images"].chunks == (1, H, W, 3)
        assert f["episodes/000000/images"].compression == "gzip"
        f.close()


def test_deterministic_bytes(tmp_path, episodes):
    a, b, c, d = (str(tmp_path / n) for n in ("a.h5", "b.h5", "c.h5", "d.h5"))
    write_dataset(a, META, episodes[:5], timestamp=False)
    write_dataset(b, META, episodes[:5], timestamp=False)
    digest = [hashlib.sha256(open(p, "rb").read()).hexdigest() for p in (a, b)]
    assert digest[0] == digest[1]
    write_dataset(c, META, episodes[:5], timestamp=True)
    write_dataset(d, META, episodes[:4], timestamp=False)
    assert (
        hashlib.sha256(open(d, "rb").read()).hexdigest() != digest[0]
    )  # the hash does see content
    with open_dataset(a) as da, open_dataset(c) as dc:
        assert dc.meta.created_utc and not da.meta.created_utc
        for i in range(5):
            assert np.array_equal(da.images(i), dc.images(i))
            assert all(np.array_equal(da.lowdim(i)[k], dc.lowdim(i)[k]) for k in da.lowdim(i))


def test_atomic_write_leaves_nothing_on_failure(tmp_path, episodes):
    path = str(tmp_path / "out.h5")
    with pytest.raises(RuntimeError):
        with DatasetWriter(path, META) as w:
            w.add(episodes[0])
            raise RuntimeError("generator crashed")
    assert os.listdir(tmp_path) == []
    # A failure must not clobber an existing good file either.
    write_dataset(path, META, episodes[:2], timestamp=False)
    before = open(path, "rb").read()
    bad = make_episode(np.random.default_rng(1), 4)
    bad.state[2, 3] = np.nan
    _one_line_error(
        lambda: write_dataset(path, META, [episodes[0], bad]),
        path,
        "episode 1",
        "state",
        "non-finite",
    )
    assert open(path, "rb").read() == before
    assert sorted(os.listdir(tmp_path)) == ["out.h5"]


def test_episode_schema_rejects_bad_arrays():
    rng = np.random.default_rng(2)
    good = make_episode(rng, 5)
    kw = {
        k: getattr(good, k)
        for k in (
            "images",
            "state",
            "gaze",
            "action",
            "gripper_close",
            "subtask",
            "success",
            "seed",
            "initial_qpos",
            "initial_qvel",
        )
    }
    _one_line_error(
        lambda: Episode(**{**kw, "state": kw["state"][:, :21]}), "'state'", "(5, 21)", "(5, 22)"
    )
    _one_line_error(
        lambda: Episode(**{**kw, "images": kw["images"].astype(np.float32)}), "'images'", "uint8"
    )
    _one_line_error(lambda: Episode(**{**kw, "action": kw["action"][:4]}), "'action'")
    _one_line_error(
        lambda: Episode(**{**kw, "gripper_close": kw["gripper_close"] * 3}), "gripper_close"
    )
    w = DatasetMeta(task="pick", subtask_names=("a",), image_size=(H, W))
    _one_line_error(lambda: good.validate(w), "'success'")


def test_executed_action_optional_and_validated(tmp_path, h5file, episodes):
    # A file written before executed_action existed still reads; the default is the label itself.
    p = _copy(h5file, tmp_path)
    with h5py.File(p, "a") as f:
        for k in ("000000", "000003"):
            del f[f"episodes/{k}/executed_action"]
    with open_dataset(p) as ds:
        rec = ds.executed_action_recorded
        assert rec.tolist() == [i not in (0, 3) for i in range(len(episodes))]
        assert np.array_equal(ds.executed_action(0), episodes[0].action)
        assert np.array_equal(ds.episode(0, images=False).executed_action, episodes[0].action)
        assert np.array_equal(ds.executed_action(1), episodes[1].executed_action)
    # Present but wrong: refused like the required keys.
    p = _copy(h5file, tmp_path, "shape.h5")
    _replace_dataset(p, 2, "executed_action", lambda T, _: np.zeros((T, 16), np.float32))
    _one_line_error(lambda: open_dataset(p), p, "episode 2", "'executed_action'", "16")
    p = _copy(h5file, tmp_path, "nan.h5")
    with h5py.File(p, "a") as f:
        f["episodes/000004/executed_action"][0, 1] = np.inf
    _one_line_error(lambda: open_dataset(p), p, "episode 4", "'executed_action'", "non-finite")
    # An Episode without it records the label (no noise), so writer and reader agree.
    e = episodes[5]
    plain = Episode(
        images=e.images,
        state=e.state,
        gaze=e.gaze,
        action=e.action,
        gripper_close=e.gripper_close,
        subtask=e.subtask,
        success=e.success,
        seed=e.seed,
        initial_qpos=e.initial_qpos,
        initial_qvel=e.initial_qvel,
    )
    assert (
        np.array_equal(plain.executed_action, e.action)
        and plain.executed_action is not plain.action
    )
    _one_line_error(
        lambda: Episode(**{**plain.__dict__, "executed_action": e.action[:-1]}), "'executed_action'"
    )


def test_truncated_file(tmp_path, h5file):
    data = open(h5file, "rb").read()
    for frac in (0.0, 0.5, 0.99):
        p = str(tmp_path / f"trunc{frac}.h5")
        open(p, "wb").write(data[: int(len(data) * frac)])
        _one_line_error(lambda: open_dataset(p), p, "truncated or corrupt")


def test_missing_key(tmp_path, h5file):
    p = _copy(h5file, tmp_path)
    with h5py.File(p, "a") as f:
        del f["episodes/000003/action"]
    _one_line_error(lambda: open_dataset(p), p, "episode 3", "missing dataset 'action'")
    p = _copy(h5file, tmp_path, "attr.h5")
    with h5py.File(p, "a") as f:
        del f["episodes/000002"].attrs["initial_qpos"]
    _one_line_error(lambda: open_dataset(p), p, "episode 2", "initial_qpos")
    p = _copy(h5file, tmp_path, "unfinished.h5")
    with h5py.File(p, "a") as f:
        del f.attrs["num_episodes"]
    _one_line_error(lambda: open_dataset(p), p, "num_episodes", "did not finish")


def test_wrong_shape_and_dtype(tmp_path, h5file):
    p = _copy(h5file, tmp_path)
    _replace_dataset(p, 1, "state", lambda T, _: np.zeros((T, 21), np.float32))
    _one_line_error(lambda: open_dataset(p), p, "episode 1", "'state'", "21")
    p = _copy(h5file, tmp_path, "dtype.h5")
    _replace_dataset(p, 4, "images", lambda T, img: img.astype(np.float32))
    _one_line_error(lambda: open_dataset(p), p, "episode 4", "'images'", "float32")


def test_nan_values(tmp_path, h5file):
    p = _copy(h5file, tmp_path)
    with h5py.File(p, "a") as f:
        f["episodes/000005/action"][1, 2] = np.nan
    _one_line_error(lambda: open_dataset(p), p, "episode 5", "'action'", "NaN")


def test_corrupt_image_chunk_detected(tmp_path, h5file):
    p = _copy(h5file, tmp_path)
    with h5py.File(p, "r") as f:
        info = f["episodes/000006/images"].id.get_chunk_info(1)
    raw = bytearray(open(p, "rb").read())
    for k in range(info.byte_offset, info.byte_offset + info.size, 7):
        raw[k] ^= 0xFF
    open(p, "wb").write(bytes(raw))
    with open_dataset(p) as ds:  # lazy: low-dim data are intact
        _one_line_error(lambda: ds.images(6, [1]), p, "episode 6", "corrupt")
    _one_line_error(lambda: open_dataset(p, check_images=True), p, "episode 6", "t=1")


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def test_cli_dataset_info(tmp_path, h5file):
    r = _cli("experiments.dataset_info", h5file)
    assert r.returncode == 0, r.stderr
    assert "episodes        20" in r.stdout and "apple" in r.stdout and "min at 10 Hz" in r.stdout
    assert "executed action stored in 20/20 episodes" in r.stdout
    p = _copy(h5file, tmp_path)
    with h5py.File(p, "a") as f:
        f["episodes/000000/state"][0, 0] = np.nan
    bad = str(tmp_path / "trunc.h5")
    open(bad, "wb").write(open(h5file, "rb").read()[:1000])
    for path in (p, bad, str(tmp_path / "nope.h5")):
        r = _cli("experiments.dataset_info", path)
        assert r.returncode == 1
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and path in lines[0] and "Traceback" not in r.stderr, r.stderr


# -- loader / split / stats ---------------------------------------------------------------------


def test_split_by_episode(h5file):
    train, val = split_episodes(20, seed=3)
    assert len(val) == 2 and len(train) == 18
    assert not set(train) & set(val) and set(train) | set(val) == set(range(20))
    assert np.array_equal(split_episodes(20, seed=3)[1], val)
    assert not np.array_equal(split_episodes(20, seed=4)[1], val)
    with open_dataset(h5file) as ds:
        lt = BatchLoader(ds, 4, split="train", seed=3, drop_last=False, with_index=True)
        lv = BatchLoader(ds, 4, split="val", seed=3, drop_last=False, with_index=True)
        seen_t = {int(e) for b in lt.epoch(0) for e in b["episode_index"]}
        seen_v = {int(e) for b in lv.epoch(0) for e in b["episode_index"]}
        assert seen_t == set(train.tolist()) and seen_v == set(val.tolist())


def test_loader_covers_every_step_once_and_is_deterministic(h5file):
    with open_dataset(h5file) as ds:
        L = BatchLoader(ds, 7, split="all", seed=1, drop_last=False, with_index=True)
        batches = list(L.epoch(0))
        assert len(batches) == len(L) == -(-ds.total_steps // 7)
        pairs = np.concatenate(
            [np.stack([b["episode_index"], b["frame_index"]], 1) for b in batches]
        )
        want = {(e, t) for e in range(ds.num_episodes) for t in range(ds.episode_lengths[e])}
        assert len(pairs) == len(want) and set(map(tuple, pairs.tolist())) == want
        b = batches[0]
        assert set(BATCH_KEYS) <= set(b)
        for k, (dt, shape) in {
            "image": (np.uint8, (7, H, W, 3)),
            "state": (np.float32, (7, 22)),
            "gaze": (np.float32, (7, 2)),
            "action": (np.float32, (7, 14)),
            "gripper_close": (np.float32, (7, 2)),
            "subtask": (np.int32, (7,)),
        }.items():
            assert b[k].dtype == dt and b[k].shape == shape, k
        for j in range(7):  # the batch row really is that episode's step
            e, t = int(b["episode_index"][j]), int(b["frame_index"][j])
            assert np.array_equal(b["image"][j], ds.images(e, [t])[0])
            assert np.array_equal(b["state"][j], ds.lowdim(e)["state"][t])
            assert np.array_equal(b["action"][j], ds.lowdim(e)["action"][t])
        same = list(
            BatchLoader(
                ds, 7, split="all", seed=1, drop_last=False, prefetch=0, with_index=True
            ).epoch(0)
        )
        assert all(np.array_equal(x[k], y[k]) for x, y in zip(batches, same) for k in x)
        other = next(
            iter(BatchLoader(ds, 7, split="all", seed=2, drop_last=False, with_index=True).epoch(0))
        )
        ep1 = next(iter(L.epoch(1)))
        assert not np.array_equal(
            other["frame_index"] * 1000 + other["episode_index"],
            b["frame_index"] * 1000 + b["episode_index"],
        )
        assert not np.array_equal(
            ep1["frame_index"] * 1000 + ep1["episode_index"],
            b["frame_index"] * 1000 + b["episode_index"],
        )
        Ld = BatchLoader(ds, 7, split="train")
        assert len(Ld) == Ld.num_steps // 7 and all(x["image"].shape[0] == 7 for x in Ld.epoch(0))
        it = iter(Ld)  # endless across epochs
        assert sum(1 for _, _ in zip(range(len(Ld) + 2), it)) == len(Ld) + 2


def test_loader_subtask_filter(tmp_path, episodes):
    with open_dataset(write_dataset(str(tmp_path / "s.h5"), META, episodes, timestamp=False)) as ds:
        L = BatchLoader(ds, 5, split="all", subtask="orange", drop_last=False)
        sub = np.concatenate([b["subtask"] for b in L.epoch(0)])
        assert len(sub) == sum(int((e.subtask == 1).sum()) for e in episodes) and (sub == 1).all()
        _one_line_error(lambda: BatchLoader(ds, 5, subtask="banana"), "banana")
    # KnotTying-style per-subtask recordings: whole episodes tagged with subtask_name.
    rng = np.random.default_rng(5)
    tagged = [make_episode(rng, 4, subtask_name=NAMES[i % 2]) for i in range(6)]
    with open_dataset(write_dataset(str(tmp_path / "k.h5"), META, tagged, timestamp=False)) as ds:
        L = BatchLoader(ds, 4, split="all", subtask="apple", drop_last=False, with_index=True)
        eps = {int(e) for b in L.epoch(0) for e in b["episode_index"]}
        assert eps == {0, 2, 4} and L.num_steps == 12


def test_stats_match_numpy_on_train_split(h5file, episodes):
    with open_dataset(h5file) as ds:
        st = compute_stats(ds, seed=3)
    train, _ = split_episodes(len(episodes), seed=3)
    S = np.concatenate([episodes[i].state for i in train]).astype(np.float64)
    A = np.concatenate([episodes[i].action for i in train]).astype(np.float64)
    np.testing.assert_allclose(st.state_mean, S.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st.state_std, S.std(0), rtol=1e-5)
    np.testing.assert_allclose(st.action_mean, A.mean(0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(st.action_std, A.std(0), rtol=1e-5)
    assert st.num_steps == len(S)
    full = np.concatenate([e.state for e in episodes]).mean(0)
    assert not np.allclose(st.state_mean, full, rtol=1e-6)  # really the train split, not everything
    back = NormStats.from_dict(__import__("json").loads(__import__("json").dumps(st.to_dict())))
    assert all(
        np.array_equal(getattr(back, k), getattr(st, k))
        for k in ("state_mean", "state_std", "action_mean", "action_std")
    )
    const = NormStats(np.zeros(22), np.full(22, 1e-4), np.zeros(14), np.full(14, 1e-4))
    assert np.isfinite(const.normalize_state(np.ones(22))).all()


# -- LeRobot ------------------------------------------------------------------------------------


def test_lerobot_round_trip(tmp_path, h5file):
    import pyarrow.parquet as pq  # in the dev extra: a missing pyarrow must fail, not skip
    import json

    from dail_jax.data.lerobot import export_lerobot, import_lerobot
    from dail_jax.io import OutputError

    out = str(tmp_path / "lr")
    export_lerobot(h5file, out)
    for rel in (
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
        "videos/observation.images.head_left/chunk-000/file-000.mp4",
    ):
        assert os.path.isfile(os.path.join(out, rel)), rel
    info = json.load(open(os.path.join(out, "meta/info.json")))
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["total_episodes"] == 20
    data = pq.read_table(os.path.join(out, "data/chunk-000/file-000.parquet"))
    assert info["total_frames"] == data.num_rows
    assert {
        "observation.state",
        "action",
        "executed_action",
        "episode_index",
        "frame_index",
        "index",
        "timestamp",
        "task_index",
    } <= set(data.column_names)
    assert info["features"]["executed_action"]["shape"] == [14]
    back = import_lerobot(out, str(tmp_path / "back.h5"), timestamp=False)
    with open_dataset(h5file) as a, open_dataset(back) as b:
        assert a.meta == b.meta and a.num_episodes == b.num_episodes
        err = []
        for i in range(a.num_episodes):
            ea, eb = a.episode(i), b.episode(i)
            for k in (
                "state",
                "gaze",
                "action",
                "executed_action",
                "gripper_close",
                "subtask",
                "success",
                "initial_qpos",
                "initial_qvel",
            ):
                assert np.array_equal(getattr(ea, k), getattr(eb, k)), (i, k)
            assert ea.seed == eb.seed and ea.images.shape == eb.images.shape
            err.append(np.abs(ea.images.astype(np.int16) - eb.images).mean())
        assert 0 < np.mean(err) < 12, err  # lossy H.264 on 16x16 colour patterns
    export_lerobot(h5file, out)  # a previous export: replaced (dail_jax.io's rule)
    assert json.load(open(os.path.join(out, "meta/info.json")))["total_episodes"] == 20
    with pytest.raises(OutputError, match="did not write"):
        export_lerobot(
            h5file, str(tmp_path)
        )  # a directory it did not write: refused before the work
    assert not glob.glob(str(tmp_path / ".lr.*"))
    _one_line_error(
        lambda: import_lerobot(str(tmp_path / "nothing"), str(tmp_path / "x.h5")), "missing"
    )
    assert not os.path.exists(tmp_path / "x.h5")


# -- realised labels (dataset.label=realised) ----------------------------------------------------


def test_realised_action_is_the_state_change_with_wrapped_angles():
    from dail_jax.data import realised_action
    from dail_jax.sim import kinematics as K

    T = 5
    rng = np.random.default_rng(3)
    pos = rng.normal(scale=0.1, size=(T, 2, 3))
    eul = np.stack([np.pi - 0.01 + 0.02 * np.arange(T)] * 3, -1)[:, None].repeat(
        2, 1
    )  # crosses +pi
    g = rng.uniform(0, 60, size=(T, 2))
    state = np.zeros((T, 22))
    for k in range(2):
        cs = np.stack([np.cos(eul[:, k]), np.sin(eul[:, k])], -1).reshape(T, 6)
        state[:, 2 + 10 * k : 12 + 10 * k] = np.concatenate([pos[:, k], cs, g[:, k, None]], -1)
    a = realised_action(state)
    assert a.shape == (T, 14) and not a[-1].any()  # the last step has no next state: hold still
    for k in range(2):
        np.testing.assert_allclose(a[:-1, 7 * k : 7 * k + 3], np.diff(pos[:, k], axis=0), atol=1e-6)
        np.testing.assert_allclose(
            a[:-1, 7 * k + 3 : 7 * k + 6], 0.02, atol=1e-5
        )  # not -2 pi + 0.02 at the wrap
        np.testing.assert_allclose(a[:-1, 7 * k + 6], np.diff(g[:, k]), atol=1e-4)
    np.testing.assert_allclose(K.wrap_angle(np.float64(np.pi + 0.01)), -np.pi + 0.01)


def test_dataset_opened_with_realised_labels(h5file):
    from dail_jax.data import realised_action

    with open_dataset(h5file, label="realised") as ds, open_dataset(h5file) as cmd:
        low, low_cmd = ds.lowdim(3), cmd.lowdim(3)
        np.testing.assert_array_equal(low["action"], realised_action(low["state"]))
        np.testing.assert_array_equal(low["state"], low_cmd["state"])
        assert not np.array_equal(low["action"], low_cmd["action"])
        s_r, s_c = compute_stats(ds, [0, 1, 2]), compute_stats(cmd, [0, 1, 2])
        assert not np.allclose(s_r.action_std, s_c.action_std)  # the statistics follow the label
    _one_line_error(
        lambda: open_dataset(h5file, label="target"), "unknown label 'target'", "command, realised"
    )


def test_config_refuses_an_unknown_label():
    from dail_jax.training import config as config_lib

    c = config_lib.base_config("pick", "pick")
    config_lib.check_config(c)  # the default, "command"
    c.dataset.label = "target"
    with pytest.raises(config_lib.ConfigError, match="dataset.label"):
        config_lib.check_config(c)
