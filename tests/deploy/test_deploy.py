"""Deploy runtime: integrity/version/shape errors, no training deps, command rules, 10 Hz loop."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from _export_artifacts import artifact
from dail_jax.deploy import runtime as deploy
from dail_jax.deploy.robot import LoopStats, Robot, run_loop

from _helpers import ROOT


def _copy(tmp_path, tmp_path_factory, fmt="stablehlo"):
    dst = tmp_path / f"copy_{fmt}"
    shutil.copytree(artifact(tmp_path_factory, fmt), dst)
    return dst


def _one_line(err):
    msg = str(err.value)
    assert msg and "\n" not in msg, msg
    return msg


# ---------------------------------------------------------------------------- integrity


@pytest.mark.parametrize("fmt", ["stablehlo", "onnx"])
def test_tampered_payload(tmp_path, tmp_path_factory, fmt):
    d = _copy(tmp_path, tmp_path_factory, fmt)
    p = d / deploy.PAYLOAD_FILES[fmt]
    blob = bytearray(p.read_bytes())
    blob[len(blob) // 2] ^= 0x01
    p.write_bytes(bytes(blob))
    with pytest.raises(deploy.ArtifactError) as e:
        deploy.Policy.load(str(d))
    assert "tampered" in _one_line(e)


@pytest.mark.parametrize("version", ["3.0", "2.7", "1.0", "x"])
def test_incompatible_version(tmp_path, tmp_path_factory, version):
    d = _copy(tmp_path, tmp_path_factory)
    meta = json.loads((d / "metadata.json").read_text())
    meta["format_version"] = version
    (d / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(deploy.ArtifactError) as e:
        deploy.Policy.load(str(d))
    msg = _one_line(e)
    assert ("incompatible" in msg or "bad format_version" in msg) and version in msg


def test_edited_metadata_is_refused(tmp_path, tmp_path_factory):
    """metadata.json carries its own sha256: an edited control_dt_s (the robot loop's rate), a
    statistic, one whitespace byte or a removed hash are each refused with one line."""
    d = _copy(tmp_path, tmp_path_factory)
    mpath = d / "metadata.json"
    good = mpath.read_bytes()
    deploy.read_metadata(str(d))  # as exported: accepted
    meta = json.loads(good)
    edits = {
        "control_dt_s": json.dumps(
            {**meta, "constants": {**meta["constants"], "control_dt_s": 0.01}}, indent=2
        ).encode(),
        "norm": json.dumps(
            {**meta, "norm": {**meta["norm"], "action_std": [1.0] * 14}}, indent=2
        ).encode(),
        "whitespace": good.replace(b'"task": ', b'"task":  ', 1),
    }
    for what, raw in edits.items():
        assert raw != good, what
        mpath.write_bytes(raw)
        with pytest.raises(deploy.ArtifactError) as e:
            deploy.Policy.load(str(d))
        assert "metadata.json was edited or is corrupt" in _one_line(e), what
    mpath.write_text(
        json.dumps({k: v for k, v in meta.items() if k != deploy.METADATA_HASH_KEY}, indent=2)
    )
    with pytest.raises(deploy.ArtifactError) as e:
        deploy.read_metadata(str(d))
    assert "has no metadata_sha256 entry" in _one_line(e)


def test_task_mismatch_is_refused_unless_forced(tmp_path_factory, capsys):
    from experiments.robot_loop import main

    path = artifact(tmp_path_factory, "stablehlo")  # exported for pick
    with pytest.raises(deploy.ArtifactError) as e:
        deploy.Policy.load(path, task="change_hands", warmup=False)
    assert "exported for task 'pick', not 'change_hands'" in _one_line(e) and "--force" in str(
        e.value
    )
    assert (
        deploy.Policy.load(path, task="change_hands", force_task=True, warmup=False).task == "pick"
    )
    assert deploy.Policy.load(path, task="pick", warmup=False).task == "pick"
    assert main(["--artifact", path, "--task", "change_hands", "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1 and err[0].startswith("error: artifact") and "not 'change_hands'" in err[0]
    ), err


def test_missing_and_foreign_artifacts(tmp_path):
    with pytest.raises(deploy.ArtifactError) as e:
        deploy.Policy.load(str(tmp_path / "nope"))
    assert "not found" in _one_line(e)
    (tmp_path / "metadata.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(deploy.ArtifactError) as e:
        deploy.Policy.load(str(tmp_path))
    assert "not a dail_jax.policy artifact" in _one_line(e)


@pytest.mark.parametrize("fmt", ["stablehlo", "onnx"])
def test_wrong_input_shape(tmp_path_factory, fmt):
    policy = deploy.Policy.load(artifact(tmp_path_factory, fmt))
    img = np.zeros((64, 64, 3), np.uint8)
    s = np.zeros(10, np.float32)
    bad = [
        (np.zeros((32, 32, 3), np.uint8), s, s, "image must have shape"),
        (img.astype(np.float32), s, s, "uint8"),
        (img, np.zeros(9, np.float32), s, "left_state must have shape"),
        (img, s, np.full(10, np.nan, np.float32), "NaN"),
    ]
    for i, l, r, want in bad:
        with pytest.raises(deploy.InputError) as e:
            policy.act(i, l, r)
        assert want in _one_line(e)
    with pytest.raises(deploy.InputError) as e:  # batched: batch sizes must agree
        policy.run(
            np.zeros((2, 64, 64, 3), np.uint8),
            np.zeros((3, 10), np.float32),
            np.zeros((2, 10), np.float32),
        )
    _one_line(e)


# ---------------------------------------------------------------------------- no training deps


@pytest.mark.parametrize("fmt", ["stablehlo", "onnx"])
def test_runtime_imports_no_flax_optax(tmp_path_factory, fmt):
    path = artifact(tmp_path_factory, fmt)
    code = f"""
import sys, numpy as np
from dail_jax.deploy.runtime import Policy
from dail_jax.deploy.robot import run_loop
p = Policy.load({path!r})
s = np.zeros(10, np.float32); s[9] = 30.0
c = p.act(np.zeros((64, 64, 3), np.uint8), s, s)
assert c.tcp_pos.shape == (2, 3)
bad = sorted(m for m in sys.modules if m.split('.')[0] in ('flax', 'optax', 'orbax', 'mujoco', 'ml_collections', 'pickle'))
print('BAD', bad)
print('JAX', 'jax' in sys.modules, 'ORT', 'onnxruntime' in sys.modules)
"""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    bad = [l for l in lines if l.startswith("BAD")][0]
    assert (
        "flax" not in bad and "optax" not in bad and "orbax" not in bad and "mujoco" not in bad
    ), bad
    # Each format pulls in only its own backend.
    backends = [l for l in lines if l.startswith("JAX")][0]
    assert backends == ("JAX True ORT False" if fmt == "stablehlo" else "JAX False ORT True"), (
        backends
    )


# ---------------------------------------------------------------------------- command rules


class _FixedBackend:
    name = "fake"

    def __init__(self, action, logit):
        self.action, self.logit = np.asarray(action, np.float32), np.asarray(logit, np.float32)

    def __call__(self, image, left, right):
        b = image.shape[0]
        return (
            np.full((b, 2), 0.5, np.float32),
            np.tile(self.action, (b, 1)),
            np.tile(self.logit, (b, 1)),
        )


def _fake_policy(tmp_path_factory, action, logit, release=None):
    meta = deploy.read_metadata(artifact(tmp_path_factory, "stablehlo"))
    meta = {**meta, "outputs": meta["outputs"][:3]}
    return deploy.Policy("fake", meta, _FixedBackend(action, logit), release)


def _state(pos, euler, g):
    e = np.asarray(euler, np.float64)
    return np.concatenate([pos, np.stack([np.cos(e), np.sin(e)], -1).reshape(-1), [g]]).astype(
        np.float32
    )


def test_command_targets_and_gripper_rule(tmp_path_factory):
    action = np.array(
        [
            0.01,
            -0.02,
            0.03,
            0.1,
            -0.05,
            0.2,
            -4.0,  # left: open a bit more
            0.0,
            0.0,
            -0.01,
            0.2,
            0.0,
            0.0,
            10.0,
        ],
        np.float32,
    )
    policy = _fake_policy(tmp_path_factory, action, [2.0, -3.0])  # left close, right not
    left = _state([0.4, 0.2, 0.25], [3.1, 0.0, -0.5], 30.0)
    right = _state([0.4, -0.2, 0.25], [np.pi - 0.05, 0.1, 0.0], 55.0)
    c = policy.act(np.zeros((64, 64, 3), np.uint8), left, right)
    np.testing.assert_allclose(c.tcp_pos, [[0.41, 0.18, 0.28], [0.4, -0.2, 0.24]], atol=1e-6)
    # Euler = atan2(sin, cos) of the state + delta, wrapped into (-pi, pi] (3.1 + 0.1 wraps negative).
    np.testing.assert_allclose(c.tcp_euler[0], [3.2 - 2 * np.pi, -0.05, -0.3], atol=1e-6)
    np.testing.assert_allclose(c.tcp_euler[1], [np.pi + 0.15 - 2 * np.pi, 0.1, 0.0], atol=1e-6)
    assert c.close.tolist() == [True, False]
    np.testing.assert_allclose(
        c.gripper_deg, [5.0, 60.0]
    )  # close -> 5 deg; right 55 + 10 clipped to open
    np.testing.assert_allclose(c.gaze, [0.5, 0.5])
    assert set(c.timing_ms) == {"preprocess", "infer", "postprocess", "total"} and not c.released
    for _ in range(4):
        policy.act(np.zeros((64, 64, 3), np.uint8), left, right)
    st = policy.timing_stats()
    assert st["total"]["n"] == 5 and st["total"]["p99"] >= st["total"]["p50"] > 0


def test_knot_tying_release_rule(tmp_path_factory):
    rule = deploy.ReleaseRule(margin_m=0.05, closed_deg=15.0, hold_steps=3)
    policy = _fake_policy(
        tmp_path_factory, np.zeros(14), [5.0, 5.0], release=rule
    )  # policy: close both
    img = np.zeros((64, 64, 3), np.uint8)
    eul = [np.pi, 0, 0]
    left = _state([0.4, 0.10, 0.25], eul, 6.0)
    near = _state([0.4, 0.08, 0.25], eul, 6.0)  # right only 2 cm to the right of left: no release
    far = _state([0.4, 0.0, 0.25], eul, 6.0)  # 10 cm to the right
    far_open = _state([0.4, 0.0, 0.25], eul, 40.0)  # right hand not closed
    assert not policy.act(img, left, near).released
    assert not policy.act(img, left, far_open).released
    got = [policy.act(img, left, far) for _ in range(6)]
    assert [c.released for c in got] == [
        True,
        True,
        True,
        False,
        False,
        False,
    ]  # once, held 3 steps
    np.testing.assert_allclose(got[0].gripper_deg, [5.0, 60.0])
    assert got[0].close.tolist() == [True, False] and got[-1].close.tolist() == [True, True]
    policy.reset()  # new episode: armed again
    assert policy.act(img, left, far).released
    # Auto: on for knot_tying artifacts, off otherwise.
    assert deploy.Policy.load(artifact(tmp_path_factory, "stablehlo")).release is None


# ---------------------------------------------------------------------------- loop


class _FakeRobot:
    def __init__(self):
        self.sent = []

    def read_image(self):
        return np.zeros((64, 64, 3), np.uint8)

    def read_arm_states(self):
        return np.stack(
            [
                _state([0.4, 0.2, 0.25], [np.pi, 0, 0], 30.0),
                _state([0.4, -0.2, 0.25], [np.pi, 0, 0], 30.0),
            ]
        )

    def send_tcp_targets(self, pos, euler):
        self.sent.append(("tcp", pos.shape, euler.shape))

    def send_gripper(self, deg):
        self.sent.append(("grip", deg.shape))


class _Clock:
    """Fake time: each act costs the next value of ``costs`` seconds."""

    def __init__(self, policy, costs):
        self.t, self.costs, self.slept = 0.0, list(costs), 0.0
        inner = policy.act

        def act(*a):
            self.t += self.costs.pop(0)
            return inner(*a)

        policy.act = act

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.slept += dt
        self.t += dt


def test_loop_deadlines(tmp_path_factory):
    policy = _fake_policy(tmp_path_factory, np.zeros(14), [0.0, 0.0])
    robot = _FakeRobot()
    assert isinstance(robot, Robot)
    clock = _Clock(policy, [0.02, 0.15, 0.03, 0.03, 0.25])  # two overruns of the 100 ms period
    stats = run_loop(policy, robot, 5, clock=clock, sleep=clock.sleep)
    assert isinstance(stats, LoopStats) and stats.steps == 5 and stats.missed == 2
    assert len(robot.sent) == 10 and robot.sent[0] == ("tcp", (2, 3), (2, 3))
    np.testing.assert_allclose(stats.act_ms, [20, 150, 30, 30, 250], atol=1e-6)
    # Held 10 Hz where it could: 0.08 s slept after cycle 0, 0.07 after cycles 2 and 3.
    assert clock.slept == pytest.approx(0.08 + 0.07 + 0.07)
    s = stats.summary()
    assert s["missed_deadlines"] == 2 and s["act"]["max"] == pytest.approx(250)
    assert "2 missed deadlines" in stats.table()


def test_robot_loop_cli_against_standin(tmp_path_factory, capsys):
    from experiments.robot_loop import main

    path = artifact(tmp_path_factory, "onnx")
    assert main(["--artifact", path, "--task", "pick", "--steps", "4", "--no-realtime"]) == 0
    out = capsys.readouterr().out
    assert "4 steps at 10 Hz" in out and "missed deadlines" in out and "Policy.act" in out
    assert main(["--artifact", path, "--task", "no_such_task", "--steps", "2", "--force"]) == 2
    assert "no scene XML" in capsys.readouterr().err


def test_standin_follows_commands():
    """Holding the measured pose keeps the TCP still; a close command closes the gripper."""
    from dail_jax.sim.standin_robot import StandInRobot

    robot = StandInRobot(image_size=(32, 32))
    assert isinstance(robot, Robot)
    s0 = robot.read_arm_states()
    img = robot.read_image()
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and img.std() > 1.0
    pos, eul = s0[:, :3], np.arctan2(s0[:, 4:9:2], s0[:, 3:9:2])
    for _ in range(3):
        robot.send_tcp_targets(pos, eul)
        robot.send_gripper(np.array([5.0, 60.0]))
        s = robot.read_arm_states()
    assert np.max(np.abs(s[:, :3] - pos)) < 5e-3
    assert s[0, 9] < 20.0 and s[1, 9] > 50.0
    target = pos + np.array([[0.03, 0.0, 0.0], [0.0, 0.0, 0.03]])
    for _ in range(5):
        robot.send_tcp_targets(target, eul)
        robot.send_gripper(np.array([5.0, 60.0]))
        s = robot.read_arm_states()
    assert np.max(np.abs(s[:, :3] - target)) < 5e-3
    assert robot.sim_time_s == pytest.approx(0.8)
