"""Export: artifacts equal the in-framework infer (both formats, batch 1 and 7), metadata, CLI."""

from __future__ import annotations

import hashlib
import json
import os

import jax
import numpy as np
import pytest

from _export_artifacts import artifact, smoke_config, smoke_norm, smoke_params
from dail_jax.analysis import rollout as attn
from dail_jax.deploy import runtime as deploy
from dail_jax.deploy import export
from dail_jax.models.pipeline import make_infer

TOL = 1e-5


@pytest.fixture(scope="module")
def setup():
    cfg = smoke_config()
    params, norm = smoke_params(cfg), smoke_norm()
    infer = jax.jit(lambda i, l, r: make_infer(cfg)(params, i, l, r, norm, return_attention=True))
    return cfg, params, norm, infer


@pytest.mark.parametrize("fmt", ["stablehlo", "onnx"])
@pytest.mark.parametrize("batch", [1, 7])
def test_artifact_equals_infer(tmp_path_factory, setup, fmt, batch):
    """Gaze end to end; action, gripper logit and rollout against infer at the artifact's gaze.

    The crop is a bilinear sample at gaze * image size, so a gaze differing by float32 ULPs
    between runtimes (~5e-7) moves the action by up to ~1e-4 on random-noise images
    (measured; see export.make_policy_at_gaze). Evaluating the reference at the artifact's
    gaze isolates the runtime's arithmetic, which must agree to 1e-5. StableHLO on the same
    XLA CPU backend is also held to 1e-5 end to end; ONNX end to end to 1e-3.
    """
    cfg, params, norm, infer = setup
    policy = deploy.Policy.load(artifact(tmp_path_factory, fmt))
    img, left, right = export.random_inputs(cfg, norm, batch, seed=10 + batch)
    got = policy.run(img, left, right)
    ref = infer(img, left, right)
    at = export.make_policy_at_gaze(cfg, params, norm, attention=True)(
        img, got["gaze"], left, right
    )
    assert got["gaze"].shape == (batch, 2)
    np.testing.assert_allclose(
        got["gaze"], np.asarray(ref["gaze"]), rtol=0, atol=TOL, err_msg=f"{fmt} gaze"
    )
    for name in ("action", "gripper_logit"):
        assert got[name].shape == ref[name].shape, name
        np.testing.assert_allclose(
            got[name], np.asarray(at[name]), rtol=0, atol=TOL, err_msg=f"{fmt} {name}"
        )
        end_to_end = TOL if fmt == "stablehlo" else 1e-3
        np.testing.assert_allclose(
            got[name], np.asarray(ref[name]), rtol=0, atol=end_to_end, err_msg=f"{fmt} {name}"
        )
    # In-graph (jnp) rollout == the numpy reference rollout (dail_jax.analysis.rollout) of the attention maps.
    assert got["attention_rollout"].shape == (batch, 23, 23)
    np.testing.assert_allclose(
        got["attention_rollout"], attn.rollout(np.asarray(at["attention"])), rtol=0, atol=TOL
    )
    # The outputs are not trivially constant (a graph returning zeros would fail here).
    assert np.std(got["action"]) > 1e-3 and np.std(got["attention_rollout"]) > 1e-4


def test_stablehlo_symbolic_batch_and_platforms(tmp_path_factory):
    path = artifact(tmp_path_factory, "stablehlo")
    with open(os.path.join(path, "model.stablehlo"), "rb") as f:
        exp = jax.export.deserialize(bytearray(f.read()))
    assert tuple(exp.platforms) == ("cpu", "cuda")
    assert str(exp.in_avals[0].shape[0]) == "b" and exp.in_avals[0].dtype == np.uint8
    assert all(str(a.shape[0]) == "b" for a in exp.out_avals)
    assert len(exp.in_avals) == 3  # weights are baked in: only image + two arm states go in


@pytest.mark.parametrize("fmt", ["stablehlo", "onnx"])
def test_metadata_and_no_pickle(tmp_path_factory, fmt):
    path = artifact(tmp_path_factory, fmt)
    assert sorted(os.listdir(path)) == sorted(["metadata.json", deploy.PAYLOAD_FILES[fmt]])
    with open(os.path.join(path, "metadata.json")) as f:
        meta = json.load(f)
    for key in (
        "format",
        "format_version",
        "dail_jax_version",
        "task",
        "model",
        "payload",
        "inputs",
        "outputs",
        "constants",
        "norm",
        "config",
        "check",
    ):
        assert key in meta, key
    with open(os.path.join(path, meta["payload"]["file"]), "rb") as f:
        blob = f.read()
    assert meta["payload"]["sha256"] == hashlib.sha256(blob).hexdigest()
    assert not blob.startswith(b"\x80")  # not a pickle stream
    assert [i["name"] for i in meta["inputs"]] == ["image", "left_state", "right_state"]
    assert [o["name"] for o in meta["outputs"]] == [
        "gaze",
        "action",
        "gripper_logit",
        "attention_rollout",
    ]
    assert meta["inputs"][0] == {**meta["inputs"][0], "shape": ["b", 64, 64, 3], "dtype": "uint8"}
    assert all(o["units"] for o in meta["inputs"] + meta["outputs"])
    np.testing.assert_allclose(meta["norm"]["action_std"], smoke_norm()["action_std"])
    assert meta["constants"]["gripper_close_cmd_deg"] == 5.0
    assert max(meta["check"]["max_abs_err_at_artifact_gaze"].values()) <= 1e-4
    for src in ("export.py", "runtime.py", "robot.py"):
        text = open(os.path.join(os.path.dirname(deploy.__file__), src)).read()
        assert "import pickle" not in text and "allow_pickle=True" not in text


def test_failed_check_leaves_nothing(tmp_path, monkeypatch):
    cfg = smoke_config()
    bad = {"gaze": 0.0, "action": 0.5, "gripper_logit": 0.0}
    monkeypatch.setattr(export, "compare", lambda *a, **k: (bad, bad))
    out = tmp_path / "art"
    with pytest.raises(export.ExportError, match="nothing written") as e:
        export.export_policy(cfg, smoke_params(cfg), smoke_norm(), str(out), "stablehlo")
    assert "\n" not in str(e.value)
    assert os.listdir(tmp_path) == []  # neither the artifact nor a temp dir


def _write_checkpoint(workdir, cfg, params, norm):
    """A checkpoint in dail_jax.training.loop's on-disk layout (orbax 'best' manager, state + meta)."""
    from dail_jax.training.loop import Checkpoints, _config_json

    ck = Checkpoints(str(workdir))
    state = {"params": params, "norm": norm, "step": np.asarray(3, np.int32)}
    meta = {
        "config": _config_json(cfg),
        "dataset": {"name": "pick", "hash": "test"},
        "norm": {k: [float(x) for x in v] for k, v in norm.items()},
        "step": 3,
        "epoch": 0,
        "val": None,
    }
    ck.save_best(3, state, meta, 1.0)
    ck.close()


def test_cli_from_checkpoint(tmp_path, setup, capsys, monkeypatch):
    from experiments.export import main

    cfg, params, norm, infer = setup
    run = tmp_path / "run"
    _write_checkpoint(run, cfg, params, norm)
    out = tmp_path / "exp"
    monkeypatch.chdir(tmp_path)  # relative paths on the command line, absolute in the metadata
    assert main(["--checkpoint", "run", "--format", "stablehlo", "--out", "exp"]) == 0
    policy = deploy.Policy.load(str(out))
    assert policy.metadata["source"]["step"] == 3 and policy.output_names == deploy.OUTPUT_NAMES
    assert policy.metadata["source"]["checkpoint"] == str(run)
    img, left, right = export.random_inputs(cfg, norm, 2, seed=5)
    got, ref = policy.run(img, left, right), infer(img, left, right)
    np.testing.assert_allclose(got["action"], np.asarray(ref["action"]), rtol=0, atol=TOL)
    capsys.readouterr()
    # A previous artifact is replaced; a directory export did not write is refused without --force
    # (dail_jax.io); a missing run is one line, exit 2.
    assert main(["--checkpoint", str(run), "--format", "stablehlo", "--out", str(out)]) == 0
    assert deploy.Policy.load(str(out)).metadata["source"]["step"] == 3
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    assert main(["--checkpoint", str(run), "--out", str(other)]) == 2
    assert main(["--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len([l for l in err if l.startswith("error:")]) == 2
    assert any("did not write" in l for l in err) and any("not found" in l for l in err)
    assert not (tmp_path / "x").exists() and os.listdir(other) == ["keep.txt"]
