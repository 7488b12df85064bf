"""Export to / import from the LeRobot dataset v3.0 layout (parquet + MP4), optional extra `lerobot`.

Layout written (one chunk, one file each; see docs/DATASET.md for every column)::

    meta/info.json                      codebase_version "v3.0", fps, features, path templates
    meta/stats.json                     mean/std/min/max/count per feature (images: per channel in [0, 1])
    meta/tasks.parquet                  task string (pandas index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: offsets, video timestamps, dail/* extras
    meta/dail_jax.json                  our DatasetMeta, so an import restores the HDF5 file attributes
    data/chunk-000/file-000.parquet     one row per step
    videos/observation.images.head_left/chunk-000/file-000.mp4   all episodes back to back, H.264 yuv420p

Why: so demonstrations can be browsed and shared with that ecosystem's tools.
State, gaze, action, executed action, gripper and labels round-trip exactly; images go through
lossy H.264, so they come back close but not equal (see ``crf``).
"""

from __future__ import annotations

import json
import os

import numpy as np

from dail_jax import io

from dail_jax.data.episode import (
    ACTION_NAMES,
    CLOSE_NAMES,
    STATE_NAMES,
    DatasetError,
    DatasetMeta,
    Episode,
)
from dail_jax.data import hdf5
from dail_jax.data.hdf5 import DatasetWriter, open_dataset
from dail_jax.data.stats import RunningMoments
from tqdm import tqdm

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASKS_PATH = "meta/tasks.parquet"
OUR_META = "meta/dail_jax.json"


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise DatasetError(
            "LeRobot interop needs pyarrow: pip install 'dail_jax[lerobot]'"
        ) from None
    return pa, pq


def video_key(camera: str) -> str:
    return f"observation.images.{camera}"


def _tasks_table(pa, tasks: list[str]):
    """tasks.parquet as pandas writes `DataFrame({"task_index": ...}, index=Index(tasks, name="task"))`:
    LeRobot reads it with pandas and looks tasks up by the index."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    schema = pa.schema(
        [("task_index", pa.int64()), ("task", pa.string())],
        metadata={b"pandas": json.dumps(pandas_meta).encode()},
    )
    return pa.table(
        {
            "task_index": pa.array(range(len(tasks)), pa.int64()),
            "task": pa.array(tasks, pa.string()),
        },
        schema=schema,
    )


def _episode_task(meta: DatasetMeta, ep_subtask_name: str) -> str:
    return f"{meta.task}:{ep_subtask_name}" if ep_subtask_name else meta.task


def _feature(dtype: str, names) -> dict:
    return {"dtype": dtype, "shape": [len(names)], "names": list(names)}


def _stat_entry(m: RunningMoments) -> dict:
    return {
        "mean": m.mean.tolist(),
        "std": m.std.tolist(),
        "min": m.min.tolist(),
        "max": m.max.tolist(),
        "count": [int(m.n)],
    }


is_export_dir = io.has_files(
    "meta/info.json", OUR_META
)  # a previous export_lerobot (marker, dail_jax.io)


def check_export_out(out_dir: str, overwrite: bool = False) -> str:
    """Refuse (io.OutputError, one line) an ``out_dir`` that is not a previous export, unless ``overwrite``."""
    return io.check_output(
        out_dir,
        own=is_export_dir,
        force=overwrite,
        flag="dst",
        tool="experiments.lerobot_convert export",
    )


def export_lerobot(
    h5_path: str,
    out_dir: str,
    *,
    crf: int = 18,
    gop: int = 2,
    overwrite: bool = False,
    image_sample: int = 512,
    progress: bool = False,
) -> str:
    """Write `h5_path` as a LeRobot v3.0 dataset directory at `out_dir` (atomic: temp dir, then rename).

    Streams one episode at a time (a parquet row group and its video frames), so RAM stays bounded.
    An existing `out_dir` is replaced only if it is a previous export (or empty), or with
    ``overwrite`` (io.OutputError before any work otherwise).
    """
    check_export_out(out_dir, overwrite)
    pa, pq = _pa()
    import imageio_ffmpeg

    ds = open_dataset(h5_path)
    meta = ds.meta
    H, W = meta.image_size
    if H % 2 or W % 2:
        raise DatasetError(f"{h5_path}: H.264 yuv420p needs even image sizes, got {H}x{W}")
    fps = meta.control_hz
    vkey = video_key(meta.camera)
    out_dir = os.path.abspath(out_dir)
    tmp = io.temp_dir(out_dir)
    try:
        for sub in ("meta/episodes/chunk-000", "data/chunk-000", f"videos/{vkey}/chunk-000"):
            os.makedirs(os.path.join(tmp, sub))
        tasks = sorted(
            {
                _episode_task(meta, ds.episode_attrs(i)["subtask_name"])
                for i in range(ds.num_episodes)
            }
        )
        task_index = {t: i for i, t in enumerate(tasks)}
        f32 = pa.float32()
        schema = pa.schema(
            [
                ("observation.state", pa.list_(f32, 22)),
                ("observation.gaze", pa.list_(f32, 2)),
                ("action", pa.list_(f32, 16)),
                ("executed_action", pa.list_(f32, 14)),
                ("subtask_index", pa.int64()),
                ("timestamp", f32),
                ("frame_index", pa.int64()),
                ("episode_index", pa.int64()),
                ("index", pa.int64()),
                ("task_index", pa.int64()),
            ]
        )
        moments = {
            "observation.state": RunningMoments(22),
            "observation.gaze": RunningMoments(2),
            "action": RunningMoments(16),
            "executed_action": RunningMoments(14),
        }
        img_m = RunningMoments(3)
        rng = np.random.default_rng(0)
        sample_p = min(1.0, image_sample / max(ds.total_steps, 1))
        writer = pq.ParquetWriter(
            os.path.join(tmp, DATA_PATH.format(chunk_index=0, file_index=0)), schema
        )
        video = imageio_ffmpeg.write_frames(
            os.path.join(tmp, VIDEO_PATH.format(video_key=vkey, chunk_index=0, file_index=0)),
            (W, H),
            fps=fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            quality=None,
            macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=["-crf", str(int(crf)), "-g", str(int(gop)), "-threads", "1"],
        )
        video.send(None)
        rows = {
            k: []
            for k in (
                "episode_index",
                "tasks",
                "length",
                "dataset_from_index",
                "dataset_to_index",
                "from_ts",
                "seed",
                "success",
                "success_all",
                "qpos",
                "qvel",
                "subtask_name",
            )
        }
        offset = 0
        it = range(ds.num_episodes)
        if progress:
            it = tqdm(it, desc="export", unit="ep")
        for i in it:
            ld, at, executed = ds.lowdim(i), ds.episode_attrs(i), ds.executed_action(i)
            T = at["length"]
            act16 = np.concatenate([ld["action"], ld["gripper_close"].astype(np.float32)], axis=1)
            task = _episode_task(meta, at["subtask_name"])
            cols = {
                "observation.state": pa.FixedSizeListArray.from_arrays(
                    pa.array(ld["state"].reshape(-1), f32), 22
                ),
                "observation.gaze": pa.FixedSizeListArray.from_arrays(
                    pa.array(ld["gaze"].reshape(-1), f32), 2
                ),
                "action": pa.FixedSizeListArray.from_arrays(pa.array(act16.reshape(-1), f32), 16),
                "executed_action": pa.FixedSizeListArray.from_arrays(
                    pa.array(executed.reshape(-1), f32), 14
                ),
                "subtask_index": pa.array(ld["subtask"].astype(np.int64)),
                "timestamp": pa.array((np.arange(T) / fps).astype(np.float32)),
                "frame_index": pa.array(np.arange(T, dtype=np.int64)),
                "episode_index": pa.array(np.full(T, i, np.int64)),
                "index": pa.array(np.arange(offset, offset + T, dtype=np.int64)),
                "task_index": pa.array(np.full(T, task_index[task], np.int64)),
            }
            writer.write_table(pa.table(cols, schema=schema))
            moments["observation.state"].update(ld["state"])
            moments["observation.gaze"].update(ld["gaze"])
            moments["action"].update(act16)
            moments["executed_action"].update(executed)
            frames = ds.images(i)
            for t in range(T):
                video.send(frames[t].tobytes())
            pick = rng.random(T) < sample_p
            if pick.any():
                img_m.update(frames[pick].reshape(-1, 3) / 255.0)
            for k, v in (
                ("episode_index", i),
                ("tasks", [task]),
                ("length", T),
                ("dataset_from_index", offset),
                ("dataset_to_index", offset + T),
                ("from_ts", offset / fps),
                ("seed", at["seed"]),
                ("success", at["success"].tolist()),
                ("success_all", at["success_all"]),
                ("qpos", at["initial_qpos"].tolist()),
                ("qvel", at["initial_qvel"].tolist()),
                ("subtask_name", at["subtask_name"]),
            ):
                rows[k].append(v)
            offset += T
        writer.close()
        video.close()
        n = ds.num_episodes
        i64 = pa.int64()
        zeros = pa.array(np.zeros(n, np.int64))
        from_ts = np.asarray(rows["from_ts"], np.float64)
        episodes = pa.table(
            {
                "episode_index": pa.array(rows["episode_index"], i64),
                "tasks": pa.array(rows["tasks"], pa.list_(pa.string())),
                "length": pa.array(rows["length"], i64),
                "data/chunk_index": zeros,
                "data/file_index": zeros,
                "dataset_from_index": pa.array(rows["dataset_from_index"], i64),
                "dataset_to_index": pa.array(rows["dataset_to_index"], i64),
                f"videos/{vkey}/chunk_index": zeros,
                f"videos/{vkey}/file_index": zeros,
                f"videos/{vkey}/from_timestamp": pa.array(from_ts),
                f"videos/{vkey}/to_timestamp": pa.array(from_ts + np.asarray(rows["length"]) / fps),
                "meta/episodes/chunk_index": zeros,
                "meta/episodes/file_index": zeros,
                "dail/seed": pa.array(rows["seed"], i64),
                "dail/success": pa.array(rows["success"], pa.list_(pa.bool_())),
                "dail/success_all": pa.array(rows["success_all"], pa.bool_()),
                "dail/initial_qpos": pa.array(rows["qpos"], pa.list_(pa.float64())),
                "dail/initial_qvel": pa.array(rows["qvel"], pa.list_(pa.float64())),
                "dail/subtask_name": pa.array(rows["subtask_name"], pa.string()),
            }
        )
        pq.write_table(episodes, os.path.join(tmp, EPISODES_PATH))
        pq.write_table(_tasks_table(pa, tasks), os.path.join(tmp, TASKS_PATH))
        fps_json = int(fps) if float(fps).is_integer() else fps
        scalar = {"shape": [1], "names": None}
        features = {
            vkey: {
                "dtype": "video",
                "shape": [H, W, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": H,
                    "video.width": W,
                    "video.codec": "h264",
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": fps_json,
                    "video.channels": 3,
                    "has_audio": False,
                },
            },
            "observation.state": _feature("float32", STATE_NAMES),
            "observation.gaze": _feature("float32", ["gaze_x", "gaze_y"]),
            "action": _feature("float32", ACTION_NAMES + CLOSE_NAMES),
            "executed_action": _feature("float32", ACTION_NAMES),
            "subtask_index": {"dtype": "int64", **scalar},
            "timestamp": {"dtype": "float32", **scalar},
            "frame_index": {"dtype": "int64", **scalar},
            "episode_index": {"dtype": "int64", **scalar},
            "index": {"dtype": "int64", **scalar},
            "task_index": {"dtype": "int64", **scalar},
        }
        for k in features:
            features[k]["fps"] = fps_json
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": "dual_ur5_sim",
            "total_episodes": n,
            "total_frames": offset,
            "total_tasks": len(tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": fps_json,
            "splits": {"train": f"0:{n}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": features,
        }
        stats = {k: _stat_entry(m) for k, m in moments.items()}
        img = _stat_entry(img_m)
        stats[vkey] = {k: ([[[v]] for v in img[k]] if k != "count" else img[k]) for k in img}
        for name, obj in (
            ("meta/info.json", info),
            ("meta/stats.json", stats),
            (OUR_META, meta.to_dict()),
        ):
            with open(os.path.join(tmp, name), "w") as fh:
                json.dump(obj, fh, indent=4)
        ds.close()
        io.commit(tmp, out_dir)
    except BaseException as e:
        ds.close()
        io.discard(tmp)
        if isinstance(e, (OSError, RuntimeError, pa.ArrowException)) and not isinstance(
            e, DatasetError
        ):
            raise DatasetError(f"{out_dir}: export failed ({type(e).__name__}: {e})") from None
        raise
    return out_dir


def import_lerobot(in_dir: str, h5_path: str, *, progress: bool = False, **writer_kw) -> str:
    """Read a LeRobot v3.0 directory written by :func:`export_lerobot` back into an HDF5 file (atomic).

    An existing `h5_path` is replaced only if it is a demonstration file (or empty), or with
    ``overwrite=True`` (a DatasetWriter argument); checked before anything is read."""
    hdf5.check_out(
        h5_path,
        writer_kw.get("overwrite", False),
        flag="dst",
        tool="experiments.lerobot_convert import",
    )
    pa, pq = _pa()
    try:
        return _import(pa, pq, in_dir, h5_path, progress, writer_kw)
    except DatasetError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError, TypeError, pa.ArrowException) as e:
        raise DatasetError(f"{in_dir}: cannot import ({type(e).__name__}: {e})") from None


def _import(pa, pq, in_dir, h5_path, progress, writer_kw) -> str:
    import imageio_ffmpeg

    def need(rel):
        p = os.path.join(in_dir, rel)
        if not os.path.exists(p):
            raise DatasetError(
                f"{in_dir}: missing {rel}"
                + (" (not exported by dail_jax?)" if rel == OUR_META else "")
            )
        return p

    with open(need("meta/info.json")) as fh:
        info = json.load(fh)
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise DatasetError(
            f"{in_dir}: codebase_version {info.get('codebase_version')!r}, expected {CODEBASE_VERSION}"
        )
    with open(need(OUR_META)) as fh:
        meta = DatasetMeta.from_dict(json.load(fh))
    H, W = meta.image_size
    vkey = video_key(meta.camera)
    episodes = pq.read_table(need(EPISODES_PATH)).to_pylist()
    data = pq.read_table(need(DATA_PATH.format(chunk_index=0, file_index=0)))
    cols = {
        k: data.column(k).combine_chunks()
        for k in (
            "observation.state",
            "observation.gaze",
            "action",
            "subtask_index",
            "episode_index",
        )
    }

    def mat(name, d):
        return cols[name].flatten().to_numpy(zero_copy_only=False).reshape(-1, d)

    state, gaze, act16 = mat("observation.state", 22), mat("observation.gaze", 2), mat("action", 16)
    # Exports made before executed_action existed lack the column: the episodes default to the label.
    executed = (
        data.column("executed_action")
        .combine_chunks()
        .flatten()
        .to_numpy(zero_copy_only=False)
        .reshape(-1, 14)
        if "executed_action" in data.column_names
        else None
    )
    sub = cols["subtask_index"].to_numpy()
    ep_index = cols["episode_index"].to_numpy()
    frames = imageio_ffmpeg.read_frames(
        need(VIDEO_PATH.format(video_key=vkey, chunk_index=0, file_index=0)), pix_fmt="rgb24"
    )
    vmeta = frames.__next__()
    if tuple(vmeta["size"]) != (W, H):
        raise DatasetError(
            f"{in_dir}: video is {vmeta['size'][0]}x{vmeta['size'][1]}, meta says {W}x{H}"
        )
    try:
        with DatasetWriter(h5_path, meta, **writer_kw) as w:
            rows = episodes
            if progress:
                rows = tqdm(rows, desc="import", unit="ep")
            for r in rows:
                a, b = int(r["dataset_from_index"]), int(r["dataset_to_index"])
                if b <= a or b > len(ep_index) or (ep_index[a:b] != r["episode_index"]).any():
                    raise DatasetError(
                        f"{in_dir}: data rows {a}:{b} do not all belong to episode "
                        f"{r['episode_index']} (only dail_jax exports can be imported)"
                    )
                imgs = np.empty((b - a, H, W, 3), np.uint8)
                for t in range(b - a):
                    try:
                        imgs[t] = np.frombuffer(next(frames), np.uint8).reshape(H, W, 3)
                    except StopIteration:
                        raise DatasetError(
                            f"{in_dir}: video ends before frame {a + t} "
                            f"(episode {r['episode_index']})"
                        ) from None
                w.add(
                    Episode(
                        images=imgs,
                        state=state[a:b],
                        gaze=gaze[a:b],
                        action=act16[a:b, :14],
                        gripper_close=act16[a:b, 14:].round().astype(np.uint8),
                        subtask=sub[a:b],
                        success=np.asarray(r["dail/success"], bool),
                        seed=r["dail/seed"],
                        initial_qpos=np.asarray(r["dail/initial_qpos"], np.float64),
                        initial_qvel=np.asarray(r["dail/initial_qvel"], np.float64),
                        success_all=r["dail/success_all"],
                        subtask_name=r["dail/subtask_name"],
                        executed_action=None if executed is None else executed[a:b],
                    )
                )
            if next(frames, None) is not None:
                raise DatasetError(
                    f"{in_dir}: video has more frames than the {len(ep_index)} data rows"
                )
    finally:
        frames.close()
    return h5_path
