"""sim.fast_mjx against MJX's own stages: same poses and dynamics, fewer operations, no leaks."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import smooth as mjx_smooth

from dail_jax.evaluation.core import stablehlo_ops
from dail_jax.sim import constants as C
from dail_jax.sim import env as E
from dail_jax.sim import fast_mjx as FK

FIELDS = (
    "qpos",
    "xanchor",
    "xaxis",
    "xpos",
    "xquat",
    "xmat",
    "xipos",
    "ximat",
    "geom_xpos",
    "geom_xmat",
    "site_xpos",
    "site_xmat",
)

# every joint type, mixed at one depth (hinge + ball + slide under "arm"), a free body whose
# quaternion is not normalised in qpos, a mocap body and a site; for the dynamics also slanted
# gravity, gravity compensation, hinge and slide springs, dampers and a camera on the free body
MIXED_XML = """
<mujoco>
  <option gravity="0.3 -1 -9.8"/>
  <worldbody>
    <body name="arm" pos="0.1 0.2 0.3" quat="0.9 0.1 0.3 0.2">
      <joint name="h0" type="hinge" axis="0 1 0" pos="0.05 0 0"/>
      <geom type="capsule" size="0.02 0.1" pos="0 0 0.1"/>
      <body name="hinge_child" gravcomp="0.7" pos="0 0.1 0.2" quat="0.7 0.7 0 0">
        <joint name="h1" type="hinge" axis="1 0 1" pos="0 0.02 0.03" stiffness="5" damping="0.3"/>
        <geom type="box" size="0.02 0.03 0.04" pos="0.01 0 0" quat="0.5 0.5 0.5 0.5"/>
        <site name="tip" pos="0 0 0.05" quat="0.9 0 0.4 0"/>
      </body>
      <body name="ball_child" pos="0.1 0 0.2">
        <joint name="b" type="ball" pos="0.01 0.02 0"/>
        <geom type="sphere" size="0.03" pos="0 0.05 0"/>
      </body>
      <body name="slide_child" pos="-0.1 0 0.2" quat="0.8 0 0 0.6">
        <joint name="s" type="slide" axis="0.3 0 1" stiffness="30" springref="0.1"/>
        <geom type="sphere" size="0.02"/>
      </body>
    </body>
    <body name="box" pos="0.5 0 0.1" gravcomp="1">
      <freejoint/>
      <camera name="on_box" pos="0.1 0 0.2" quat="0.9 0.1 0 0.3"/>
      <geom type="box" size="0.03 0.03 0.03" pos="0.01 0 0"/>
    </body>
    <body name="target" mocap="true" pos="0 0.5 0.5">
      <geom type="sphere" size="0.01" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""


def _worlds(mj_model, n, seed):
    """n worlds of random joint positions (quaternions in qpos left unnormalised) and mocaps."""
    m = E.put_model(mj_model)
    d0 = mjx.put_data(mj_model, mujoco.MjData(mj_model))
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    qpos = d0.qpos + 0.5 * jax.random.normal(k[0], (n, mj_model.nq))
    qvel = jax.random.normal(k[3], (n, mj_model.nv))
    mocap_pos = d0.mocap_pos + 0.1 * jax.random.normal(k[1], (n,) + d0.mocap_pos.shape)
    mocap_quat = d0.mocap_quat + 0.3 * jax.random.normal(k[2], (n,) + d0.mocap_quat.shape)
    return m, jax.vmap(lambda q, v, p, r: d0.replace(qpos=q, qvel=v, mocap_pos=p, mocap_quat=r))(
        qpos, qvel, mocap_pos, mocap_quat
    )


def _ops(fn, d):
    return stablehlo_ops(jax.jit(jax.vmap(fn)).lower(d).as_text())


def _assert_same_poses(m, d, atol):
    ref = jax.jit(jax.vmap(lambda x: mjx.kinematics(m, x)))(d)
    new = jax.jit(jax.vmap(lambda x: FK.kinematics(m, x)))(d)
    for f in FIELDS:
        np.testing.assert_allclose(getattr(new, f), getattr(ref, f), atol=atol, rtol=0, err_msg=f)


# the KnotTying scene (a rope of many links) compiles longest: in make test, not make test-fast
KNOT = pytest.param("assets/knot_tying.xml", marks=pytest.mark.slow, id="assets/knot_tying.xml")


@pytest.mark.parametrize("xml", [C.PICK_XML, KNOT])
def test_matches_mjx_on_the_task_scenes_in_a_quarter_of_the_ops(xml):
    env = E.Env(xml_path=xml)
    assert FK.supported(env.mjx_model)
    m, d = _worlds(env.mj_model, 8, seed=0)
    _assert_same_poses(m, d, atol=2e-6)
    ours, theirs = _ops(lambda x: FK.kinematics(m, x), d), _ops(lambda x: mjx.kinematics(m, x), d)
    assert ours * 3 < theirs, (ours, theirs)


def test_matches_mjx_for_every_joint_type_and_mocap():
    mj = mujoco.MjModel.from_xml_string(MIXED_XML)
    m, d = _worlds(mj, 16, seed=1)
    assert FK.supported(m)
    _assert_same_poses(m, d, atol=2e-6)


STAGES = ("kinematics", "com_pos", "camlight", "crb", "com_vel", "passive", "rne")
DYNAMICS = (
    "subtree_com",
    "_impl.cinert",
    "cdof",
    "cam_xpos",
    "cam_xmat",
    "_impl.crb",
    "_impl.M",
    "cvel",
    "cdof_dot",
    "qfrc_passive",
    "qfrc_gravcomp",
    "qfrc_bias",
)


def _get(d, field):
    for part in field.split("."):
        d = getattr(d, part)
    return np.asarray(d)


def _stages(m, d, stage_of):
    """MJX's position and velocity stages in mjx.step's order, each from ``stage_of(name)``; then
    rne with the acceleration term, whose result goes to ``qfrc_inverse`` (for comparison)."""
    for name in STAGES:
        d = stage_of(name)(m, d)
    d = d.replace(qacc=0.3 * d.qvel[::-1])
    return d.replace(qfrc_inverse=stage_of("rne")(m, d, flg_acc=True).qfrc_bias)


def _run_stages(m, d, ours):
    stage_of = (lambda n: getattr(FK, n)) if ours else (lambda n: FK._MJX[n])
    return jax.jit(jax.vmap(lambda x: _stages(m, x, stage_of)))(d)


@pytest.mark.parametrize("scene", [C.PICK_XML, KNOT, "mixed"])
def test_dynamics_stages_match_mjx(scene):
    mj = (
        mujoco.MjModel.from_xml_string(MIXED_XML)
        if scene == "mixed"
        else E.Env(xml_path=scene).mj_model
    )
    m, d = _worlds(mj, 8, seed=4)
    assert FK.supported(m) and FK._passive_supported(m)
    ref, new = _run_stages(m, d, ours=False), _run_stages(m, d, ours=True)
    for f in DYNAMICS + ("qfrc_inverse",):
        want = _get(ref, f)
        assert want.size and np.any(want), f  # every compared quantity is exercised
        np.testing.assert_allclose(
            _get(new, f), want, rtol=0, atol=2e-6 * max(1.0, np.abs(want).max()), err_msg=f
        )
    if scene == C.PICK_XML:
        dd = ref  # the worlds after MJX's stages: what each stage's program is lowered for
        ours = sum(_ops(lambda x, n=n: getattr(FK, n)(m, x), dd) for n in STAGES[1:])
        theirs = sum(_ops(lambda x, n=n: FK._MJX[n](m, x), dd) for n in STAGES[1:])
        assert ours * 3 < theirs, (ours, theirs)


def test_advance_integrates_every_joint_type_as_mjx_does():
    m, d = _worlds(mujoco.MjModel.from_xml_string(MIXED_XML), 8, seed=6)
    d = jax.jit(jax.vmap(lambda x: mjx.forward(m, x)))(d)  # one program (op by op it took ~100 s)
    ref = jax.jit(jax.vmap(lambda x: FK._MJX["_advance"](m, x, x.act_dot, x.qacc)))(d)
    new = jax.jit(jax.vmap(lambda x: FK._advance(m, x, x.act_dot, x.qacc)))(d)
    assert np.abs(np.asarray(new.qpos) - np.asarray(d.qpos)).max() > 1e-3  # it moved
    for f in ("qpos", "qvel", "qacc_warmstart", "time"):
        np.testing.assert_allclose(getattr(new, f), getattr(ref, f), atol=1e-6, rtol=0, err_msg=f)


def test_falls_back_to_mjx_for_a_body_with_two_joints():
    mj = mujoco.MjModel.from_xml_string("""
  <mujoco><worldbody><body pos="0 0 1" gravcomp="1"><joint type="hinge" axis="1 0 0"/><joint type="hinge" axis="0 1 0"/>
  <geom type="sphere" size="0.1" pos="0 0 0.2"/><camera pos="0 0 0.1"/></body></worldbody></mujoco>""")
    m, d = _worlds(mj, 4, seed=2)
    assert not FK.supported(m)
    ref, new = _run_stages(m, d, ours=False), _run_stages(m, d, ours=True)
    for f in FIELDS + DYNAMICS + ("qfrc_inverse",):
        np.testing.assert_array_equal(_get(new, f), _get(ref, f), err_msg=f)


@pytest.mark.parametrize("what", ["ball spring", "tendon"])
def test_passive_falls_back_to_mjx_where_it_does_not_cover(what):
    extra = {
        "ball spring": (
            '<joint name="b" type="ball" pos="0.01 0.02 0"/>',
            '<joint name="b" type="ball" pos="0.01 0.02 0" stiffness="2"/>',
        ),
        "tendon": (
            "</worldbody>",
            '</worldbody><tendon><fixed name="t" stiffness="3" damping="0.1">'
            '<joint joint="h0" coef="1"/><joint joint="s" coef="-0.5"/></fixed></tendon>',
        ),
    }[what]
    mj = mujoco.MjModel.from_xml_string(MIXED_XML.replace(*extra))
    m, d = _worlds(mj, 4, seed=5)
    assert FK.supported(m) and not FK._passive_supported(m)
    # tendon lengths and velocities, if any; jitted: op by op this took most of the test's time
    d = jax.jit(
        jax.vmap(lambda x: mjx_smooth.tendon(m, FK.com_vel(m, FK.com_pos(m, FK.kinematics(m, x)))))
    )(d)
    ref = jax.jit(jax.vmap(lambda x: FK._MJX["passive"](m, x)))(d)
    new = jax.jit(jax.vmap(lambda x: FK.passive(m, x)))(d)
    for f in ("qfrc_passive", "qfrc_gravcomp"):
        np.testing.assert_array_equal(_get(new, f), _get(ref, f), err_msg=f)


@pytest.mark.slow
def test_step_uses_it_and_plain_mjx_step_is_left_alone():
    env = E.Env(xml_path=C.PICK_XML)
    m, d = _worlds(env.mj_model, 2, seed=3)
    plain_before = _ops(lambda x: mjx.step(m, x), d)
    fast = _ops(lambda x: FK.step(m, x), d)
    plain_after = _ops(lambda x: mjx.step(m, x), d)
    assert plain_after == plain_before  # the switch is off again once FK.step has traced
    assert 2 * fast < plain_before, (fast, plain_before)
    one = jax.jit(jax.vmap(lambda x: FK.step(m, x)))(d)
    ref = jax.jit(jax.vmap(lambda x: mjx.step(m, x)))(d)
    for f in ("qpos", "qvel", "xpos", "geom_xmat"):
        np.testing.assert_allclose(getattr(one, f), getattr(ref, f), atol=1e-4, rtol=0, err_msg=f)


@pytest.mark.slow
def test_env_option_switches_back_to_mjx():
    fast, plain = E.Env(xml_path=C.PICK_XML), E.Env(xml_path=C.PICK_XML, fast_mjx=False)
    assert fast.mjx_step is FK.step and plain.mjx_step is mjx.step
    s_fast, s_plain = fast.reset(jax.random.PRNGKey(0)), plain.reset(jax.random.PRNGKey(0))
    np.testing.assert_allclose(s_fast.data.site_xpos, s_plain.data.site_xpos, atol=2e-6, rtol=0)


def test_version_check_names_the_tested_range():
    FK.check_version("4.2.0")
    FK.check_version("4.2.7")
    for untested in ("4.3.0", "3.2.7", "5.0", "dev"):
        with pytest.raises(
            FK.UntestedMJXError, match=r"tested with mujoco-mjx 4\.2\.x, not " + untested
        ):
            FK.check_version(untested)


def test_import_patches_nothing_and_an_untested_mjx_is_refused_before_patching():
    import subprocess
    import sys

    code = """
from mujoco.mjx._src import smooth
import dail_jax.sim.env
from dail_jax.sim import fast_mjx as FK
assert not hasattr(smooth.kinematics, "mjx_original"), "patched at import"
FK._mjx_version = lambda: "9.9.0"
try:
  dail_jax.sim.env.Env()
except FK.UntestedMJXError:
  pass
else:
  raise AssertionError("no error")
assert not hasattr(smooth.kinematics, "mjx_original"), "patched on an untested version"
FK._mjx_version = lambda: "4.2.0"
dail_jax.sim.env.Env()
assert smooth.kinematics.mjx_original is FK._MJX["kinematics"]
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
