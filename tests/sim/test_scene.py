"""Scene: both grippers pick their fruit in MJX (close on it, lift 10 cm, it stays between the fingers)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dail_jax.sim import constants as C
from dail_jax.sim import demo
from dail_jax.sim.env import Env

B, T = 8, 30  # same shapes as tests/sim/test_controller.py: one compiled rollout for both
LIFT = demo.LIFT


def test_collision_filter():
    """Arm links touch nothing: only pads-objects, objects-table, objects-objects are pairs."""
    env = Env()
    m = env.mj_model
    names = lambda g: m.geom(g).name
    pads, objs = set(C.FINGER_PAD_GEOMS), {"apple", "orange"}
    can = lambda a, b: (
        (m.geom_contype[a] & m.geom_conaffinity[b]) or (m.geom_contype[b] & m.geom_conaffinity[a])
    )
    pairs = {
        (names(a), names(b)) for a in range(m.ngeom) for b in range(a + 1, m.ngeom) if can(a, b)
    }
    for a, b in pairs:
        kinds = {
            ("pad" if n in pads else "obj" if n in objs else "table" if n == C.TABLE_GEOM else n)
            for n in (a, b)
        }
        assert kinds <= {"pad", "obj", "table"} and "obj" in kinds, (a, b)
    assert len(pairs) == 4 * 2 + 2 + 1


@pytest.mark.slow
def test_grippers_lift_fruit():
    env = Env(object_xy_noise=0.015)
    s0 = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(5), B))
    adr = env.object_qadr  # [apple, orange]: left arm -> apple, right -> orange
    obj_xy, obj_z = demo.object_xy_z(env, np.asarray(s0.data.qpos))
    s, arm = jax.jit(jax.vmap(env.rollout_to))(s0, *demo.fruit_lift_targets(obj_xy, obj_z, T))
    assert not bool(jnp.any(s.failed))
    qpos = np.asarray(s.data.qpos)
    sid = [env.mj_model.site(n).id for n in C.TCP_SITES]
    tcp = np.asarray(s.data.site_xpos)[:, sid]
    for i, a in enumerate(adr):
        p = qpos[:, a : a + 3]
        assert np.all(p[:, 2] - obj_z[i] > 0.9 * LIFT), p[:, 2]
        assert np.all(np.linalg.norm(p - tcp[:, i], axis=-1) < 0.02)
        # the fingers are held open by the fruit: command 5 deg, measured near the 7 cm gap.
        g = np.asarray(arm)[:, -1, 10 * i + 9]
        assert np.all(g > 40.0), g
