"""The shipped CPU-scale Pick Transformer (assets/pretrained/, `make run` evaluates it) loads with
the current code and still picks the apple and the orange closed loop."""

import os

import pytest

from dail_jax import tasks
from dail_jax.evaluation import inputs, run

from _helpers import ROOT

SHIPPED = os.path.join(ROOT, "assets", "pretrained", "pick_cpu_transformer")


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir(SHIPPED), reason="no shipped checkpoint")
def test_shipped_checkpoint_loads_and_succeeds():
    ck = inputs.load_checkpoint(SHIPPED, "pick")
    assert ck["config"].model.name == "transformer" and int(ck["config"].dataset.image_size) == 64
    size = sum(os.path.getsize(os.path.join(SHIPPED, f)) for f in os.listdir(SHIPPED))
    assert size <= 2e6  # float16 params: git keeps files under 2 MB
    task = tasks.get_task("pick")
    starts, seeds = inputs.random_starts(task, 1000, 8)  # the CPU scale's evaluation positions
    res, _, _ = run.evaluate(
        task, [run.Policy("model", "shipped", ck)], starts, seeds, progress=False
    )
    rates = {k: v["success_rate"] for k, v in res["models"][0]["subtasks"].items()}
    # the shipped float16 copy picked the apple in 7 and the orange in 7 of these 8 episodes (31 and
    # 26 of 32 on more of the same positions; docs/TRAINING.md); an untrained policy picks none.
    assert rates["apple"] >= 0.75 and rates["orange"] >= 0.625, rates
    assert all(
        f["reason"] == "timeout" for f in res["models"][0]["failed_worlds"]
    )  # no broken worlds
