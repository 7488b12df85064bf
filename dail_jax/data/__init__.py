"""Demonstration datasets: on-disk format (HDF5), loader, normalisation stats, LeRobot interop.

See docs/DATASET.md for the format, key by key.
"""

from dail_jax.data.episode import (  # noqa: F401
    ACTION_DIM,
    CONTROL_HZ,
    FORMAT_NAME,
    FORMAT_VERSION,
    LABELS,
    NO_SUBTASK,
    STATE_DIM,
    DatasetError,
    DatasetMeta,
    Episode,
    realised_action,
)
from dail_jax.data.hdf5 import Dataset, DatasetWriter, now_utc, open_dataset, write_dataset  # noqa: F401
from dail_jax.data.loader import BATCH_KEYS, BatchLoader, split_episodes  # noqa: F401
from dail_jax.data.stats import NormStats, compute_stats  # noqa: F401
