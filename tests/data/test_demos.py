"""The demo generator through its CLI: a readable file, the same bytes for the same seed, and the
executed (noise-perturbed) actions stored next to the labels."""

import hashlib
import os

import numpy as np
import pytest

from dail_jax.data import open_dataset
from dail_jax.tasks import rollout
from _helpers import PICK_DEMOS_XDIST_GROUP, pick_demos_cli_args

pytestmark = pytest.mark.slow  # generates demonstrations (pyproject.toml's slow marker)

# One xdist work unit with tests/training/test_learning.py (tests/conftest.py), which runs after
# this file on the same worker and generates the same demonstrations (_helpers.PICK_DEMOS).
XDIST_GROUP = PICK_DEMOS_XDIST_GROUP
DEMO_ARGS = pick_demos_cli_args()


def _sha(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def test_generate_demos_file_readable_and_repeatable(tmp_path):
    from experiments import generate_demos

    p1, p2 = str(tmp_path / "a.h5"), str(tmp_path / "b.h5")
    assert generate_demos.main(DEMO_ARGS + ["--out", p1, "--video", "1"]) == 0
    assert generate_demos.main(DEMO_ARGS + ["--out", p2]) == 0
    assert _sha(p1) == _sha(p2)  # same seed -> same bytes
    assert os.path.getsize(str(tmp_path / "a_videos" / "episode_000000.mp4")) > 1000
    ds = open_dataset(p1)
    assert ds.meta.task == "pick" and tuple(ds.meta.subtask_names) == ("apple", "orange")
    assert ds.num_episodes == 3
    for i in range(3):
        ep = ds.episode(i)
        T = ep.length
        assert ep.images.shape == (T, 16, 16, 3) and ep.images.std() > 5
        assert ep.success.all()
        assert ((ep.gaze >= 0) & (ep.gaze <= 1)).all()
        np.testing.assert_array_equal(ep.state[:, :2], ep.gaze)
        assert set(np.unique(ep.subtask)) <= {-1, 0, 1} and ep.subtask[0] == 0
        assert ep.gripper_close[:, 0].max() == 1 and ep.gripper_close[:, 1].max() == 1
    # a different seed gives different episodes
    p3 = str(tmp_path / "c.h5")
    seed8 = DEMO_ARGS[: DEMO_ARGS.index("--seed")] + ["--seed", "8", "--no-progress"]
    assert generate_demos.main(seed8 + ["--out", p3]) == 0
    assert _sha(p3) != _sha(p1)


def test_generated_file_stores_executed_actions(tmp_path):
    from experiments import generate_demos

    p = str(tmp_path / "a.h5")
    assert generate_demos.main(DEMO_ARGS + ["--out", p]) == 0
    noise = rollout.demo_noise_config()
    with open_dataset(p) as ds:
        assert ds.executed_action_recorded.all()
        perturbed = 0
        for i in range(ds.num_episodes):
            label, ran = ds.lowdim(i)["action"], ds.executed_action(i)
            diff = (ran - label).reshape(-1, 2, 7)
            moved = np.any(diff != 0, axis=(1, 2))
            perturbed += int(moved.sum())
            assert np.all(diff[..., 6] == 0)  # gripper angle is not perturbed (grip_sd = 0)
            # offsets are Gaussian with the configured sd: nothing near 8 sd
            assert (
                np.abs(diff[..., :3]).max() < 8 * noise.pos_sd
                and np.abs(diff[..., 3:6]).max() < 8 * noise.rot_sd
            )
            assert moved.mean() < 0.9  # most steps run the label as is
        assert perturbed > 0, (
            "the demo noise (prob 0.05 per step) perturbed no step of three episodes"
        )
