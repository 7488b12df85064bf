"""HDF5 demonstration files: an atomic, deterministic streaming writer and a validating reader.

Layout (every key, dtype and unit in ``docs/DATASET.md``)::

    /                      attrs: format, format_version, task, subtask_names, image_height, ...
    /episodes/000000/      images (T,H,W,3) u1 | state (T,22) f4 | gaze (T,2) f4 | action (T,14) f4
                           gripper_close (T,2) u1 | subtask (T,) i1 | executed_action (T,14) f4
                           attrs: length, seed, success (S,) u1, success_all, initial_qpos, ...

Why HDF5: per-frame chunks let the loader read one compressed image at a time
without touching the rest of the file; checksums (fletcher32 on the low-dim
arrays, zlib's adler32 inside every gzip image chunk) turn silent corruption
into a read error.

How a generator uses the writer (episodes are written as they finish, so RAM
holds one batch of worlds at a time; the file only appears at ``path`` when the
``with`` block exits without an exception)::

    from dail_jax.data import DatasetMeta, DatasetWriter, Episode

    meta = DatasetMeta(task="pick", subtask_names=("apple", "orange"),
                       image_size=(256, 256), seed=cfg.seed, config=cfg.to_dict())
    with DatasetWriter("data/pick.h5", meta) as writer:
        for batch in generate_batches(cfg):           # batched MJX rollouts
            for i in range(batch.num_worlds):
                if batch.success_all[i] or cfg.keep_failures:
                    writer.add(Episode(
                        images=batch.images[i, :T_i], state=batch.state[i, :T_i],
                        gaze=batch.gaze[i, :T_i], action=batch.action[i, :T_i],
                        executed_action=batch.executed[i, :T_i],
                        gripper_close=batch.close[i, :T_i], subtask=batch.subtask[i, :T_i],
                        success=batch.success[i], seed=batch.seeds[i],
                        initial_qpos=batch.qpos0[i], initial_qvel=batch.qvel0[i]))
"""

from __future__ import annotations

import datetime
import json
import os
import threading
import zlib
from concurrent.futures import ThreadPoolExecutor
from typing import Iterable

import h5py
import numpy as np

from dail_jax import io
from dail_jax.data.episode import (
    ACTION_DIM,
    CLOSE_DIM,
    FORMAT_NAME,
    FORMAT_VERSION,
    GAZE_DIM,
    LABELS,
    STATE_DIM,
    DatasetError,
    DatasetMeta,
    Episode,
    realised_action,
)

EPISODES = "episodes"
# name -> (dtype, trailing shape); leading axis is T.
LOWDIM_SPEC = {
    "state": (np.float32, (STATE_DIM,)),
    "gaze": (np.float32, (GAZE_DIM,)),
    "action": (np.float32, (ACTION_DIM,)),
    "gripper_close": (np.uint8, (CLOSE_DIM,)),
    "subtask": (np.int8, ()),
}
# Written by this version, optional on read: files from before it lack them and read with the
# default below (the label itself, i.e. what a noise-free generator executed).
OPTIONAL_LOWDIM_SPEC = {
    "executed_action": (np.float32, (ACTION_DIM,)),
}
EPISODE_ATTRS = (
    "length",
    "seed",
    "success",
    "success_all",
    "initial_qpos",
    "initial_qvel",
    "subtask_name",
)
FILE_ATTRS = (
    "format",
    "format_version",
    "task",
    "subtask_names",
    "image_height",
    "image_width",
    "control_hz",
    "camera",
    "seed",
    "config_json",
    "dail_jax_version",
    "created_utc",
    "num_episodes",
    "total_steps",
)


def episode_key(i: int) -> str:
    return f"{i:06d}"


def now_utc() -> str:
    return datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat()


def is_dataset_file(path: str | os.PathLike) -> bool:
    """An HDF5 file written by ``DatasetWriter`` (its ``format`` attribute): the writer's marker."""
    try:
        if not h5py.is_hdf5(path):
            return False
        with h5py.File(path, "r") as f:
            return _attr_str(f.attrs.get("format", "")) == FORMAT_NAME
    except (OSError, ValueError):
        return False


def check_out(
    path: str | os.PathLike,
    force: bool = False,
    flag: str = "--out",
    tool: str = "dail_jax's dataset writer",
) -> str:
    """Refuse (``io.OutputError``, one line) to write a dataset over a file that is not one."""
    return io.check_output(
        os.fspath(path), own=is_dataset_file, kind="file", force=force, flag=flag, tool=tool
    )


def _str_array(items: Iterable[str]) -> np.ndarray:
    return np.array(list(items), dtype=h5py.string_dtype())


COMPRESSIONS = ("gzip", "lzf", "none")  # image-chunk codecs DatasetWriter accepts


class DatasetWriter:
    """Streams episodes into ``path`` atomically.

    Writes to a hidden ``.<name>.tmp-XXXX.h5`` in the same directory (``dail_jax.io``; mode
    0666 minus the umask); ``close()`` writes the episode count, fsyncs and renames onto
    ``path``. Any exception inside the ``with`` block (or ``abort()``) deletes the temporary
    file, so a half-written file never sits at ``path``. An existing ``path`` is replaced only
    if it is a dataset file (``is_dataset_file``) or empty, or with ``overwrite=True``;
    otherwise ``io.OutputError`` before anything is written.

    Deterministic: no HDF5 object timestamps (``track_times=False``), attributes
    written in a fixed order, config stored as sorted JSON. With
    ``timestamp=False`` the same episodes give a byte-identical file; with
    ``timestamp=True`` only the ``created_utc`` attribute differs.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        meta: DatasetMeta,
        *,
        compression: str = "gzip",
        compression_level: int = 4,
        timestamp: bool = True,
        overwrite: bool = False,
        num_workers: int | None = None,
    ):
        self.path = os.fspath(path)
        self._closed = True  # until the temp file exists (abort() and __del__ look at it)
        check_out(self.path, overwrite, flag="output")
        if compression not in COMPRESSIONS:
            raise DatasetError(
                f"compression must be one of {', '.join(COMPRESSIONS)}, got '{compression}'"
            )
        if timestamp and not meta.created_utc:
            meta = DatasetMeta.from_dict({**meta.to_dict(), "created_utc": now_utc()})
        self.meta = meta
        self._comp = None if compression == "none" else compression
        self._comp_opts = compression_level if compression == "gzip" else None
        workers = min(8, os.cpu_count() or 1) if num_workers is None else int(num_workers)
        self._pool = (
            ThreadPoolExecutor(workers, thread_name_prefix="dail_jax-deflate")
            if (workers > 1 and compression == "gzip")
            else None
        )
        self._tmp = io.temp_file(self.path)
        self._n = 0
        self._steps = 0
        self._closed = False
        try:
            self._f = h5py.File(self._tmp, "w")
            self._write_file_attrs()
            self._eps = self._f.create_group(EPISODES)
        except BaseException:
            self.abort()
            raise

    def _write_file_attrs(self) -> None:
        m, a = self.meta, self._f.attrs
        a["format"] = FORMAT_NAME
        a["format_version"] = np.int64(FORMAT_VERSION)
        a["task"] = m.task
        a["subtask_names"] = _str_array(m.subtask_names)
        a["image_height"] = np.int64(m.image_size[0])
        a["image_width"] = np.int64(m.image_size[1])
        a["control_hz"] = np.float64(m.control_hz)
        a["camera"] = m.camera
        a["seed"] = np.int64(m.seed)
        a["config_json"] = m.config_json()
        a["dail_jax_version"] = m.dail_jax_version
        a["created_utc"] = m.created_utc

    def _dataset(self, g: h5py.Group, name: str, data: np.ndarray, chunks: tuple) -> None:
        g.create_dataset(
            name,
            data=data,
            chunks=chunks,
            compression=self._comp,
            compression_opts=self._comp_opts,
            shuffle=False,
            fletcher32=True,
            track_times=False,
        )

    def _images(self, g: h5py.Group, images: np.ndarray) -> None:
        """gzip: frames are deflated in a thread pool (zlib releases the GIL) and stored with
        write_direct_chunk -- HDF5's own filter would compress serially. No fletcher32 here:
        the zlib stream's adler32 already detects a corrupt image chunk."""
        T, H, W, _ = images.shape
        if self._comp != "gzip":
            self._dataset(g, "images", images, (1, H, W, 3))
            return
        d = g.create_dataset(
            "images",
            shape=images.shape,
            dtype=np.uint8,
            chunks=(1, H, W, 3),
            compression="gzip",
            compression_opts=self._comp_opts,
            track_times=False,
        )
        level = self._comp_opts
        frames = [images[t].tobytes() for t in range(T)]
        packed = (
            self._pool.map(lambda b: zlib.compress(b, level), frames)
            if self._pool is not None
            else (zlib.compress(b, level) for b in frames)
        )
        for t, raw in enumerate(packed):
            d.id.write_direct_chunk((t, 0, 0, 0), raw, 0)

    @property
    def num_episodes(self) -> int:
        return self._n

    def add(self, episode: Episode) -> int:
        """Validate against the meta and append; returns the episode index."""
        if self._closed:
            raise DatasetError(f"{self.path}: writer is closed")
        try:
            episode.validate(self.meta)
        except DatasetError as e:
            raise DatasetError(f"{self.path}: episode {self._n}: {e}") from None
        T = episode.length
        g = self._eps.create_group(episode_key(self._n))
        H, W = self.meta.image_size
        self._images(g, episode.images)
        for name, (dtype, tail) in {**LOWDIM_SPEC, **OPTIONAL_LOWDIM_SPEC}.items():
            self._dataset(g, name, getattr(episode, name).astype(dtype, copy=False), (T,) + tail)
        a = g.attrs
        a["length"] = np.int64(T)
        a["seed"] = np.int64(episode.seed)
        a["success"] = episode.success.astype(np.uint8)
        a["success_all"] = np.uint8(episode.success_all)
        a["initial_qpos"] = episode.initial_qpos.astype(np.float64)
        a["initial_qvel"] = episode.initial_qvel.astype(np.float64)
        a["subtask_name"] = episode.subtask_name
        self._n += 1
        self._steps += T
        return self._n - 1

    def close(self) -> str:
        """Finish the file and move it into place; returns the final path."""
        if self._closed:
            return self.path
        try:
            self._f.attrs["num_episodes"] = np.int64(self._n)
            self._f.attrs["total_steps"] = np.int64(self._steps)
            self._f.close()
            with open(self._tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            io.commit(self._tmp, self.path)
            dfd = os.open(os.path.dirname(os.path.abspath(self.path)), os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        return self.path

    def abort(self) -> None:
        """Drop everything written so far; nothing is left on disk."""
        self._closed = True
        if getattr(self, "_pool", None) is not None:
            self._pool.shutdown(wait=True)
        f = getattr(self, "_f", None)
        if f is not None:
            try:
                f.close()
            except Exception:
                pass
        if os.path.exists(self._tmp):
            os.remove(self._tmp)

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __del__(self):
        if not getattr(self, "_closed", True):
            self.abort()


def write_dataset(
    path: str | os.PathLike, meta: DatasetMeta, episodes: Iterable[Episode], **kw
) -> str:
    """Convenience: write an iterable of episodes (streamed) and return the path."""
    with DatasetWriter(path, meta, **kw) as w:
        for ep in episodes:
            w.add(ep)
    return w.path


def _attr_str(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


class Dataset:
    """An open, validated demonstration file.

    Low-dimensional arrays (state, gaze, action, gripper, subtask: ~100 bytes a
    step) are read and checked on open and kept in RAM; images stay on disk and
    are read a frame at a time (:meth:`images`). Thread-safe reads (h5py holds
    a global lock; we add our own so prefetch threads cannot interleave).
    """

    def __init__(
        self, path: str | os.PathLike, *, check_images: bool = False, label: str = "command"
    ):
        if label not in LABELS:
            raise DatasetError(f"unknown label {label!r}; valid: {', '.join(LABELS)}")
        self.label = label
        self.path = os.fspath(path)
        self._lock = threading.RLock()
        self._fast: dict = {}
        if not os.path.exists(self.path):
            raise DatasetError(f"{self.path}: file not found")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as e:
            raise DatasetError(
                f"{self.path}: not a readable HDF5 file (truncated or corrupt): {e}"
            ) from None
        try:
            self._load(check_images)
        except DatasetError:
            self._f.close()
            raise
        except (OSError, KeyError, ValueError, TypeError, RuntimeError) as e:
            self._f.close()
            raise DatasetError(f"{self.path}: unreadable ({type(e).__name__}: {e})") from None

    # -- validation -------------------------------------------------------
    def _err(self, msg: str, ep: int | None = None) -> DatasetError:
        where = f"{self.path}: " if ep is None else f"{self.path}: episode {ep}: "
        return DatasetError(where + msg)

    def _load(self, check_images: bool) -> None:
        a = self._f.attrs
        if _attr_str(a.get("format", "")) != FORMAT_NAME:
            raise self._err(f"not a {FORMAT_NAME} file (attribute 'format' is {a.get('format')!r})")
        version = int(a.get("format_version", -1))
        if version != FORMAT_VERSION:
            raise self._err(
                f"format_version {version} is not supported (this reader reads {FORMAT_VERSION})"
            )
        missing = [k for k in FILE_ATTRS if k not in a]
        if missing:
            hint = (
                " (writer did not finish?)"
                if set(missing) & {"num_episodes", "total_steps"}
                else ""
            )
            raise self._err(f"missing file attribute(s) {missing}{hint}")
        try:
            config = json.loads(_attr_str(a["config_json"]))
        except json.JSONDecodeError as e:
            raise self._err(f"attribute 'config_json' is not valid JSON: {e}") from None
        self.meta = DatasetMeta(
            task=_attr_str(a["task"]),
            subtask_names=[_attr_str(s) for s in a["subtask_names"]],
            image_size=(int(a["image_height"]), int(a["image_width"])),
            seed=int(a["seed"]),
            config=config,
            control_hz=float(a["control_hz"]),
            camera=_attr_str(a["camera"]),
            dail_jax_version=_attr_str(a["dail_jax_version"]),
            created_utc=_attr_str(a["created_utc"]),
        )
        if EPISODES not in self._f:
            raise self._err(f"missing group '/{EPISODES}'")
        n = int(a["num_episodes"])
        g = self._f[EPISODES]
        names = sorted(g.keys())
        if names != [episode_key(i) for i in range(n)]:
            raise self._err(
                f"file says {n} episodes but group '/{EPISODES}' holds {len(names)} "
                f"(expected keys 000000..{episode_key(n - 1) if n else '-'})"
            )
        self._groups = [g[episode_key(i)] for i in range(n)]
        self._lowdim: list[dict[str, np.ndarray]] = []
        self._executed: list[np.ndarray] = []
        self._executed_recorded: list[bool] = []
        self._attrs: list[dict] = []
        H, W = self.meta.image_size
        S = len(self.meta.subtask_names)
        for i, eg in enumerate(self._groups):
            for k in ("images",) + tuple(LOWDIM_SPEC):
                if k not in eg:
                    raise self._err(f"missing dataset '{k}'", i)
            for k in EPISODE_ATTRS:
                if k not in eg.attrs:
                    raise self._err(f"missing attribute '{k}'", i)
            T = int(eg.attrs["length"])
            img = eg["images"]
            if img.dtype != np.uint8 or img.shape != (T, H, W, 3):
                raise self._err(
                    f"'images' is {img.dtype}{img.shape}, expected uint8{(T, H, W, 3)}", i
                )
            arrays = {}
            for k, (dtype, tail) in {**LOWDIM_SPEC, **OPTIONAL_LOWDIM_SPEC}.items():
                if k not in eg:  # only optional keys get here (required ones were checked above)
                    continue
                d = eg[k]
                if d.dtype != dtype or d.shape != (T,) + tail:
                    raise self._err(
                        f"'{k}' is {d.dtype}{d.shape}, expected {np.dtype(dtype)}{(T,) + tail}", i
                    )
                try:
                    arrays[k] = d[()]
                except OSError as e:
                    raise self._err(f"corrupt data in '{k}': {e}", i) from None
            at = {k: eg.attrs[k] for k in EPISODE_ATTRS}
            try:
                ep = Episode(
                    images=np.zeros((T, 1, 1, 3), np.uint8),
                    **arrays,
                    success=np.asarray(at["success"]),
                    seed=int(at["seed"]),
                    initial_qpos=np.asarray(at["initial_qpos"]),
                    initial_qvel=np.asarray(at["initial_qvel"]),
                    success_all=bool(at["success_all"]),
                    subtask_name=_attr_str(at["subtask_name"]),
                )
                if ep.success.shape != (S,):
                    raise DatasetError(f"'success' has {ep.success.shape[0]} flags, expected {S}")
                if ep.subtask.size and ep.subtask.max() >= S:
                    raise DatasetError(
                        f"'subtask' label {int(ep.subtask.max())} out of range for {S} subtasks"
                    )
                if ep.subtask_name and ep.subtask_name not in self.meta.subtask_names:
                    raise DatasetError(
                        f"subtask_name '{ep.subtask_name}' is not a subtask of this task"
                    )
            except DatasetError as e:
                raise self._err(str(e), i) from None
            if check_images:
                for t in range(T):
                    try:
                        img[t]
                    except OSError as e:
                        raise self._err(f"corrupt image at t={t}: {e}", i) from None
            low = ep.lowdim()
            if (
                self.label == "realised"
            ):  # what training reads as "action" (the stored label stays in the file)
                low = dict(low, action=realised_action(low["state"]))
            self._lowdim.append(low)
            self._executed.append(ep.executed_action)
            self._executed_recorded.append("executed_action" in arrays)
            self._attrs.append(
                {
                    "length": T,
                    "seed": ep.seed,
                    "success": ep.success,
                    "success_all": ep.success_all,
                    "initial_qpos": ep.initial_qpos,
                    "initial_qvel": ep.initial_qvel,
                    "subtask_name": ep.subtask_name,
                }
            )
        self.episode_lengths = np.array([d["length"] for d in self._attrs], dtype=np.int64)
        if int(self.episode_lengths.sum()) != int(a["total_steps"]):
            raise self._err(
                f"attribute total_steps={int(a['total_steps'])} but episodes hold "
                f"{int(self.episode_lengths.sum())} steps"
            )

    # -- access -----------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._groups)

    def __len__(self) -> int:
        return self.num_episodes

    @property
    def total_steps(self) -> int:
        return int(self.episode_lengths.sum())

    def lowdim(self, i: int) -> dict[str, np.ndarray]:
        """state/gaze/action/gripper_close/subtask of episode i (in RAM, do not mutate); "action"
        is the stored label, or the realised state change when opened with ``label="realised"``."""
        return self._lowdim[i]

    def episode_attrs(self, i: int) -> dict:
        return self._attrs[i]

    def executed_action(self, i: int) -> np.ndarray:
        """(T, 14) action the simulator ran in episode i (label + injected noise); for an episode
        written before the key existed, the label itself (see :attr:`executed_action_recorded`)."""
        return self._executed[i]

    @property
    def executed_action_recorded(self) -> np.ndarray:
        """(num_episodes,) bool: True where the file stores ``executed_action`` (False: defaulted)."""
        return np.asarray(self._executed_recorded, dtype=bool)

    def images(self, i: int, ts=None, executor=None) -> np.ndarray:
        """Frames `ts` (ints, any order, repeats allowed) of episode i; all frames if None."""
        T = int(self.episode_lengths[i])
        ts = np.arange(T) if ts is None else np.asarray(ts, dtype=np.int64).reshape(-1)
        return self.frames(np.full(ts.shape, i), ts, executor=executor)

    def frames(self, episodes, ts, executor=None) -> np.ndarray:
        """Images at (episodes[k], ts[k]) pairs, shape (len(ts), H, W, 3).

        For gzip files (the default) the compressed chunks are fetched under the
        lock and inflated outside it, in `executor` if given (a thread pool):
        zlib releases the GIL, so decoding scales with cores while h5py's own
        filter pipeline would run serially under its global lock.
        """
        episodes = np.asarray(episodes, dtype=np.int64).reshape(-1)
        ts = np.asarray(ts, dtype=np.int64).reshape(-1)
        H, W = self.meta.image_size
        out = np.empty((ts.size, H, W, 3), np.uint8)
        jobs = []
        e = -1
        try:
            with self._lock:
                for e in np.unique(episodes).tolist():
                    rows = np.flatnonzero(episodes == e)
                    d = self._groups[e]["images"]
                    if ts[rows].min() < 0 or ts[rows].max() >= d.shape[0]:
                        raise self._err(f"frame index out of range [0, {d.shape[0]})", e)
                    nfilt = self._fast_gzip(d)
                    for r in rows.tolist():
                        if nfilt:
                            m, raw = d.id.read_direct_chunk((int(ts[r]), 0, 0, 0))
                            jobs.append((out, r, m | (2 if nfilt == 1 else 0), raw, e))
                        else:  # one read per frame: h5py's list (fancy) selection is ~100x slower
                            d.read_direct(out, np.s_[int(ts[r])], np.s_[r])
            e = -1
            if executor is not None and len(jobs) > 1:
                list(executor.map(self._inflate_into, jobs))
            else:
                for job in jobs:
                    self._inflate_into(job)
        except OSError as err:
            raise self._err(f"corrupt image data: {err}", e if e >= 0 else None) from None
        except zlib.error as err:
            raise DatasetError(f"{self.path}: {err}") from None
        return out

    @staticmethod
    def _inflate_into(job) -> None:
        out, j, mask, raw, ep = job
        payload = (
            raw if mask & 2 else raw[:-4]
        )  # strip the fletcher32 checksum (zlib's adler32 still checks)
        try:
            data = payload if mask & 1 else zlib.decompress(payload)
        except zlib.error as err:
            raise zlib.error(f"episode {ep}: corrupt image data (zlib: {err})") from None
        if len(data) != out[j].nbytes:
            raise zlib.error(
                f"episode {ep}: corrupt image chunk inflates to {len(data)} bytes, "
                f"expected {out[j].nbytes}"
            )
        out[j] = np.frombuffer(data, np.uint8).reshape(out.shape[1:])

    def _fast_gzip(self, d) -> int:
        """Number of filters (1: deflate, 2: deflate + fletcher32) if chunks can be inflated by us, else 0."""
        key = d.id.id
        if key not in self._fast:
            dcpl = d.id.get_create_plist()
            filters = [dcpl.get_filter(k)[0] for k in range(dcpl.get_nfilters())]
            ok = filters in (
                [h5py.h5z.FILTER_DEFLATE],
                [h5py.h5z.FILTER_DEFLATE, h5py.h5z.FILTER_FLETCHER32],
            )
            self._fast[key] = len(filters) if ok and d.chunks == (1,) + d.shape[1:] else 0
        return self._fast[key]

    def episode(self, i: int, *, images: bool = True) -> Episode:
        """Episode i as an :class:`Episode` (images (T,0,0,3)-shaped placeholder if images=False)."""
        if not 0 <= i < self.num_episodes:
            raise IndexError(f"episode {i} out of range [0, {self.num_episodes})")
        at = self._attrs[i]
        img = self.images(i) if images else np.zeros((at["length"], 0, 0, 3), np.uint8)
        return Episode(
            images=img,
            **{k: v.copy() for k, v in self._lowdim[i].items()},
            success=at["success"].copy(),
            seed=at["seed"],
            initial_qpos=at["initial_qpos"].copy(),
            initial_qvel=at["initial_qvel"].copy(),
            success_all=at["success_all"],
            subtask_name=at["subtask_name"],
            executed_action=self._executed[i].copy(),
        )

    def __iter__(self):
        for i in range(self.num_episodes):
            yield self.episode(i)

    def close(self) -> None:
        with self._lock:
            if self._f.id.valid:
                self._f.close()

    def __enter__(self) -> "Dataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def open_dataset(
    path: str | os.PathLike, *, check_images: bool = False, label: str = "command"
) -> Dataset:
    """Open and validate a demonstration file; any problem raises a one-line DatasetError.

    check_images=True also decompresses and checksums every image chunk (slow on
    big files; by default image chunks are checked when they are read). ``label`` (LABELS):
    what ``lowdim(i)["action"]`` holds, the stored command or the realised state change.
    """
    return Dataset(path, check_images=check_images, label=label)
