"""Demo generator output: the executed (noise-perturbed) actions are stored next to the labels."""

import numpy as np
import pytest

from dail_jax.data import open_dataset
from dail_jax.tasks import rollout

pytestmark = pytest.mark.slow  # generates demonstrations (pyproject.toml's slow marker)


def test_generated_file_stores_executed_actions(tmp_path):
    from experiments import generate_demos

    p = str(tmp_path / "a.h5")
    # the same arguments as tests/tasks/test_tasks.py's generator test, so the compiled rollout is cached
    args = [
        "--task",
        "pick",
        "--num",
        "2",
        "--batch-size",
        "2",
        "--image-size",
        "32",
        "--seed",
        "7",
        "--no-progress",
        "--out",
        p,
    ]
    assert generate_demos.main(args) == 0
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
            "the demo noise (prob 0.05 per step) perturbed no step of two episodes"
        )
