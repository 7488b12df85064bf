"""The JAX camera against MuJoCo's own ray caster (mj_ray), plus shading/vmap/jit properties."""

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from dail_jax.sim import render

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PICK_XML = os.path.join(ROOT, "assets", "pick.xml")

# Several primitive types on free bodies, a static table, a camera on a rotating arm, a fixed
# camera, spot + directional light, materials, an invisible (alpha 0) geom and a hidden-group geom.
SCENE_XML = """
<mujoco>
  <asset>
    <material name="floor" rgba="0.3 0.35 0.4 1" specular="0.1"/>
    <material name="red" rgba="0.8 0.1 0.1 1" emission="0.1"/>
    <material name="ghost" rgba="0 1 0 0"/>
  </asset>
  <default><geom contype="0" conaffinity="0"/></default>
  <visual><headlight ambient="0.1 0.1 0.1" diffuse="0.3 0.3 0.3" specular="0.1 0.1 0.1"/></visual>
  <worldbody>
    <light name="sun" directional="true" dir="0.3 0.2 -1" diffuse="0.6 0.6 0.6" castshadow="true"/>
    <light name="spot" pos="0.5 -0.5 1.5" dir="-0.3 0.3 -1" cutoff="60" diffuse="0.4 0.4 0.4"/>
    <geom name="floor" type="plane" size="2 2 0.1" material="floor"/>
    <geom name="table" type="box" pos="0.6 0 0.2" size="0.3 0.4 0.02" rgba="0.6 0.4 0.2 1"/>
    <geom name="pillar" type="cylinder" pos="0.6 0.5 0.2" size="0.05 0.2" rgba="0.2 0.7 0.3 1"/>
    <geom name="ghost" type="sphere" pos="0.3 0 0.5" size="0.1" material="ghost"/>
    <geom name="hidden" type="box" pos="0.35 0 0.4" size="0.05 0.05 0.05" group="3"/>
    <camera name="fixed" pos="-0.4 0 0.9" xyaxes="0 -1 0 0.6 0 0.8" fovy="60"/>
    <body name="arm" pos="0 0 1.0">
      <inertial pos="0 0 0" mass="0.1" diaginertia="1e-3 1e-3 1e-3"/>
      <joint name="pan" type="hinge" axis="0 0 1" range="-0.6 0.6"/>
      <joint name="tilt" type="hinge" axis="0 1 0" range="-0.3 0.3"/>
      <camera name="head" pos="0 0 0" xyaxes="0 -1 0 0.7 0 0.7" fovy="55"/>
    </body>
    <body name="b_sphere" pos="0.5 0 0.35"><freejoint/><geom type="sphere" size="0.06" material="red"/></body>
    <body name="b_box" pos="0.6 0.1 0.3"><freejoint/><geom type="box" size="0.05 0.03 0.08" rgba="0.1 0.3 0.9 1"/></body>
    <body name="b_caps" pos="0.7 -0.1 0.3"><freejoint/><geom type="capsule" size="0.03 0.07" rgba="0.9 0.8 0.1 1"/></body>
    <body name="b_ell" pos="0.5 0.2 0.3"><freejoint/><geom type="ellipsoid" size="0.07 0.04 0.03" rgba="0.7 0.2 0.8 1"/></body>
    <body name="b_cyl" pos="0.6 -0.25 0.3"><freejoint/><geom type="cylinder" size="0.04 0.05" rgba="0.2 0.8 0.8 1"/></body>
  </worldbody>
</mujoco>
"""
GEOMGROUP = np.array(render.VISUAL_GEOMGROUP, np.uint8)
render_jit = jax.jit(render.render, static_argnames=("block_size", "with_depth"))


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(SCENE_XML)


def random_state(m, rng):
    """Free bodies scattered over the table with random orientations; random camera pan/tilt."""
    d = mujoco.MjData(m)
    for j in range(m.njnt):
        adr = m.jnt_qposadr[j]
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            d.qpos[adr : adr + 3] = rng.uniform([0.35, -0.35, 0.25], [0.85, 0.35, 0.45])
            q = rng.normal(size=4)
            d.qpos[adr + 3 : adr + 7] = q / np.linalg.norm(q)
        elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            d.qpos[adr] = rng.uniform(*m.jnt_range[j])
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    return d


def mj_ray_image(m, d, cam_id, h, w):
    """Reference: mj_ray through pixel centres, rays built here from MuJoCo's camera convention."""
    fovy = np.radians(m.cam_fovy[cam_id])
    th = np.tan(fovy / 2)
    pos, mat = d.cam_xpos[cam_id], d.cam_xmat[cam_id].reshape(3, 3)
    seg = np.full((h, w), -1, np.int32)
    dist = np.full((h, w), -1.0)
    vecs = np.zeros((h, w, 3))
    gid = np.zeros(1, np.int32)
    for i in range(h):
        for j in range(w):
            x = (2 * (j + 0.5) / w - 1) * th * w / h
            y = (1 - 2 * (i + 0.5) / h) * th
            v = mat @ np.array([x, y, -1.0])
            vecs[i, j] = v / np.linalg.norm(v)
            dist[i, j] = mujoco.mj_ray(m, d, pos, vecs[i, j], GEOMGROUP, 1, -1, gid)
            seg[i, j] = gid[0]
    return seg, dist, (pos, vecs)


def agreement(m, d, seg, ref, ref_dist, rays):
    """(exact, tie-aware) fraction of pixels whose geom id equals mj_ray's.

    Tie-aware also accepts a different geom when mj_ray's float64 distance to OUR geom along the
    same ray equals its nearest distance (coincident surfaces, e.g. two capsules of one radius on
    one axis): there the id is decided by rounding noise, not by the camera.
    """
    seg = np.asarray(seg)
    same = seg == ref
    tie = np.zeros_like(same)
    pos, vecs = rays
    for i, j in zip(*np.nonzero(~same & (seg >= 0) & (ref >= 0))):
        g = seg[i, j]
        x = mujoco.mju_rayGeom(
            d.geom_xpos[g], d.geom_xmat[g], m.geom_size[g], pos, vecs[i, j], int(m.geom_type[g])
        )
        tie[i, j] = x >= 0 and abs(x - ref_dist[i, j]) <= 1e-5 * max(1.0, ref_dist[i, j])
    return same.mean(), (same | tie).mean()


# Tile culling on the test scene: its box and cylinder groups (2 geoms each) are cut to 1
# candidate per 8x8 tile, up to 4 crowded tiles a world cast densely.
CULL_TEST = dict(cull_tile=8, cull_k=1, cull_spill=4)


@pytest.mark.parametrize("cull", [{}, CULL_TEST], ids=["dense", "culled"])
def test_seg_matches_mj_ray(model, cull):
    m = model
    scene = render.Scene.create(m, **cull)
    rng = np.random.default_rng(0)
    h, w = 24, 32
    cams = {name: render.Camera.create(m, name, h, w) for name in ("head", "fixed")}
    fn = jax.jit(render.render_seg, static_argnums=(3,))
    culled = jax.jit(lambda c, p: render._cull(c, scene, p)[2] if cull else True)
    agree, total, seen, n_culled = 0, 0, set(), 0
    for k in range(8):
        d = random_state(m, rng)
        for name, cam in cams.items():
            n_culled += not culled(cam, render.Poses.from_data(d))
            seg, dist = fn(cam, scene, render.Poses.from_data(d), 256)
            ref_seg, ref_dist, rays = mj_ray_image(m, d, cam.cam_id, h, w)
            seg, dist = np.asarray(seg), np.asarray(dist)
            exact, _ = agreement(m, d, seg, ref_seg, ref_dist, rays)
            agree += exact * seg.size
            total += seg.size
            same = (seg == ref_seg) & (ref_seg >= 0)
            np.testing.assert_allclose(dist[same], ref_dist[same], rtol=2e-4, atol=2e-5)
            seen |= set(np.unique(ref_seg).tolist())
    frac = agree / total
    assert frac >= 0.995, f"geom-id agreement {frac:.4f}"
    # every geom type was on screen, the invisible and hidden-group geoms never were
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in seen if g >= 0}
    assert {"floor", "table", "pillar"} <= names
    types = {int(m.geom_type[g]) for g in seen if g >= 0}
    assert types == {0, 2, 3, 4, 5, 6}, types
    assert "ghost" not in names and "hidden" not in names
    if cull:  # most images went through the culled caster, not its dense fallback
        assert scene.culled_groups and n_culled >= 12, n_culled


def test_camera_convention(model):
    """A sphere on the camera's -z axis lands at the image centre; one up-right lands top-right."""
    m = model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    cam = render.Camera.create(m, "fixed", 21, 31)
    pos, mat = d.cam_xpos[cam.cam_id], d.cam_xmat[cam.cam_id].reshape(3, 3)
    scene = render.Scene.create(m)
    gid = m.body_geomadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "b_sphere")]
    fn = jax.jit(render.render_seg)
    for local in ((0, 0, -0.5), (0.12, 0.08, -0.5)):
        dd = mujoco.MjData(m)
        mujoco.mj_kinematics(m, dd)
        mujoco.mj_camlight(m, dd)
        dd.geom_xpos[gid] = pos + mat @ np.asarray(local, float)
        seg, _ = fn(cam, scene, render.Poses.from_data(dd))
        rows, cols = np.nonzero(np.asarray(seg) == gid)
        assert rows.size > 4
        # pinhole projection: +x is image right, +y is image up (row 0 = top), fovy vertical
        th = np.tan(np.radians(m.cam_fovy[cam.cam_id]) / 2)
        x_ndc, y_ndc = local[0] / 0.5 / (th * 31 / 21), local[1] / 0.5 / th
        row, col = (1 - y_ndc) * 21 / 2 - 0.5, (x_ndc + 1) * 31 / 2 - 0.5
        assert abs(rows.mean() - row) < 0.5 and abs(cols.mean() - col) < 0.5, (rows, cols, row, col)


def _posed(xml, h, w):
    """(model, data after kinematics + camlight, camera "c" at h x w) of a test scene."""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    return m, d, render.Camera.create(m, "c", h, w)


def _hit_points(m, d, depth):
    """World point (h, w, 3) each pixel's ray hits, from the depth image of camera 0."""
    h, w = depth.shape
    dirs = render.pixel_dirs(float(m.cam_fovy[0]), h, w) @ d.cam_xmat[0].reshape(3, 3).T
    return (d.cam_xpos[0] + depth.reshape(-1, 1) * dirs).reshape(h, w, 3)


def test_rgb_lit_faces_brighter():
    """A box lit by a directional light only: its lit top face is brighter than a side face."""
    xml = """
    <mujoco>
      <visual><headlight active="0"/></visual>
      <worldbody>
        <light directional="true" dir="0 0 -1" diffuse="0.8 0.8 0.8" ambient="0.1 0.1 0.1"
               specular="0 0 0"/>
        <geom name="box" type="box" size="0.2 0.2 0.2" rgba="0.9 0.9 0.9 1"/>
        <camera name="c" pos="1.0 0 0.9" xyaxes="0 1 0 -0.6 0 0.8" fovy="50"/>
      </worldbody>
    </mujoco>"""
    m, d, cam = _posed(xml, 32, 32)
    rgb, seg, depth = render_jit(
        cam, render.Scene.create(m), render.Poses.from_data(d), with_depth=True
    )
    rgb, seg, depth = np.asarray(rgb), np.asarray(seg), np.asarray(depth)
    assert rgb.dtype == np.uint8 and rgb.shape == (32, 32, 3) and seg.dtype == np.int32
    # classify box pixels by the world z of the hit point: top face z = 0.2
    z = _hit_points(m, d, depth)[..., 2]
    top = (seg == 0) & (np.abs(z - 0.2) < 1e-3)
    side = (seg == 0) & (z < 0.19)
    assert top.sum() > 20 and side.sum() > 20
    lum = rgb.astype(float).mean(-1)
    # top: ambient + full diffuse; side: ambient only (n.l = 0)
    assert lum[top].min() > lum[side].max() + 50
    np.testing.assert_allclose(lum[top].mean(), 255 * 0.9 * 0.9, atol=2)
    np.testing.assert_allclose(lum[side].mean(), 255 * 0.9 * 0.1, atol=2)
    assert np.all(rgb[seg < 0] == 0)  # black background


def test_shadows_darken_floor():
    xml = """
    <mujoco>
      <visual><headlight active="0"/></visual>
      <worldbody>
        <light directional="true" dir="0 0 -1" diffuse="0.8 0.8 0.8" ambient="0.2 0.2 0.2"
               specular="0 0 0" castshadow="true"/>
        <geom type="plane" size="1 1 0.1" rgba="1 1 1 1"/>
        <geom type="sphere" pos="0 0 0.3" size="0.1" rgba="1 0 0 0.5"/>
        <camera name="c" pos="0.6 0 1.2" xyaxes="0 1 0 -0.9 0 0.44" fovy="45"/>
      </worldbody>
    </mujoco>"""
    m, d, cam = _posed(xml, 48, 48)
    poses = render.Poses.from_data(d)
    rgb_s, seg, depth = render_jit(
        cam, render.Scene.create(m, shadows=True), poses, with_depth=True
    )
    rgb_n, _ = render_jit(cam, render.Scene.create(m, shadows=False), poses)
    rgb_s, rgb_n, seg, depth = map(np.asarray, (rgb_s, rgb_n, seg, depth))
    hitp = _hit_points(m, d, depth)
    under = (seg == 0) & (np.linalg.norm(hitp[..., :2], axis=-1) < 0.09)
    away = (seg == 0) & (np.linalg.norm(hitp[..., :2], axis=-1) > 0.12)
    assert under.sum() > 5 and away.sum() > 100
    np.testing.assert_array_equal(rgb_s[away], rgb_n[away])
    assert np.all(rgb_s[under] == round(255 * 0.2)) and np.all(rgb_n[under] == 255)


def test_vmap_jit_matches_single(model):
    """mjx kinematics on a batch of worlds, vmapped render == per-world renders."""
    m = model
    mx = mjx.put_model(m)
    scene = render.Scene.create(m)
    cam = render.Camera.create(m, "head", 16, 20)
    rng = np.random.default_rng(1)
    qpos = np.stack([random_state(m, rng).qpos for _ in range(4)]).astype(np.float32)

    def kin(q):
        return mjx.camlight(mx, mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=q)))

    dx = jax.jit(jax.vmap(kin))(jnp.asarray(qpos))
    one = lambda d: render.render(cam, scene, d, block_size=128)
    rgb_b, seg_b = jax.jit(jax.vmap(one))(dx)
    assert rgb_b.shape == (4, 16, 20, 3) and seg_b.shape == (4, 16, 20)
    one_jit = jax.jit(one)
    for k in range(4):
        rgb_k, seg_k = one_jit(jax.tree.map(lambda x: x[k], dx))
        np.testing.assert_array_equal(np.asarray(seg_b[k]), np.asarray(seg_k))
        assert np.abs(np.asarray(rgb_b[k], int) - np.asarray(rgb_k, int)).max() <= 1
    # render_batch (lax.map over padded world chunks) gives the vmapped images exactly
    for w in (3, 4, 0):  # 4 worlds in chunks of 3 (padded), one chunk, plain vmap
        rgb_c, seg_c = jax.jit(
            lambda d: render.render_batch(cam, scene, d, 128, worlds_per_call=w)
        )(dx)
        np.testing.assert_array_equal(np.asarray(rgb_c), np.asarray(rgb_b))
        np.testing.assert_array_equal(np.asarray(seg_c), np.asarray(seg_b))
    # the worlds differ (the camera moves), and the seg matches mj_ray on the mjx state
    assert np.any(np.asarray(seg_b[0]) != np.asarray(seg_b[1]))
    d = random_state(m, np.random.default_rng(1))  # same first state as qpos[0]
    ref, ref_dist, rays = mj_ray_image(m, d, cam.cam_id, 16, 20)
    assert agreement(m, d, seg_b[0], ref, ref_dist, rays)[0] >= 0.99


def test_split_groups_gives_the_same_pixels(model):
    """One fusion per geom type (Scene.split_groups, the default) is a compile-time choice: rgb,
    seg and depth are bit-identical to the fused caster, shadow rays included."""
    d = random_state(model, np.random.default_rng(3))
    cam = render.Camera.create(model, "head", 24, 32)
    poses = render.Poses.from_data(d)
    fused = render.Scene.create(model, shadows=True, split_groups=False)
    split = render.Scene.create(model, shadows=True)
    assert len(fused.groups) >= 5 and split.split_groups and not fused.split_groups
    lowered = lambda sc: jax.jit(lambda p: render.render(cam, sc, p)).lower(poses).as_text()
    assert lowered(split).count("optimization_barrier") >= len(split.groups)
    assert "optimization_barrier" not in lowered(fused)
    a = render_jit(cam, fused, poses, with_depth=True)
    b = render_jit(cam, split, poses, with_depth=True)
    assert np.any(np.asarray(a[1]) >= 0)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_bad_input(model):
    with pytest.raises(ValueError, match="no camera named"):
        render.Camera.create(model, "nope", 8, 8)
    with pytest.raises(ValueError, match="geomgroup needs"):
        render.Scene.create(model, geomgroup=(1, 1))


def _pick_states(m, rng, n):
    """``n`` random joint states of the Pick scene after kinematics + camlight."""
    out = []
    for _ in range(n):
        d = mujoco.MjData(m)
        for j in range(m.njnt):
            adr = m.jnt_qposadr[j]
            if int(m.jnt_type[j]) in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                lo, hi = m.jnt_range[j] if m.jnt_limited[j] else (-1.0, 1.0)
                d.qpos[adr] = rng.uniform(lo, hi)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        out.append(d)
    return out


@pytest.mark.parametrize(
    "cull", [{}, dict(cull_tile=8, cull_k=4, cull_spill=8)], ids=["dense", "culled"]
)
def test_pick_scene_seg_matches_mj_ray(cull):
    m = mujoco.MjModel.from_xml_path(PICK_XML)
    scene = render.Scene.create(m, **cull)
    cam = render.Camera.create(m, "head_left", 32, 32)
    fn = jax.jit(render.render_seg)
    culled = jax.jit(lambda p: render._cull(cam, scene, p)[2] if cull else False)
    exact, tie_aware = [], []
    for d in _pick_states(m, np.random.default_rng(2), 3):
        assert not culled(render.Poses.from_data(d))  # the culled caster, not its fallback
        seg, _ = fn(cam, scene, render.Poses.from_data(d))
        ref, ref_dist, rays = mj_ray_image(m, d, cam.cam_id, 32, 32)
        e, t = agreement(m, d, seg, ref, ref_dist, rays)
        exact.append(e)
        tie_aware.append(t)
        rgb, _ = render_jit(cam, scene, render.Poses.from_data(d))
        assert np.asarray(rgb).max() > 0
    # The arm's joint/link capsules share surfaces (same radius, same axis), where either id is
    # right; count those as ties and require the rest to match.
    assert np.mean(tie_aware) >= 0.995, (exact, tie_aware)
    assert np.mean(exact) >= 0.95, (exact, tie_aware)


def _stack(states):
    return jax.tree.map(lambda *x: jnp.stack(x), *[render.Poses.from_data(d) for d in states])


# slow: it compiles the culled caster in each of its entry points
@pytest.mark.slow
def test_tile_culling_gives_the_dense_pixels():
    """Scene.create(cull_tile=...) on the Pick scene: seg and depth exactly the dense caster's,
    rgb within 1/255 (shading fuses differently), through the culled caster itself (no
    fallback), through its crowded-tile spill, through the per-call dense fallback (K = 3: some
    worlds have more crowded tiles than spill slots), and through render / render_seg /
    render_batch (chunked); the image is not a multiple of the tile."""
    m = mujoco.MjModel.from_xml_path(PICK_XML)
    cam = render.Camera.create(m, "head_left", 30, 36)
    states = _pick_states(m, np.random.default_rng(5), 6)
    # the arm at qpos0: folded, its many geoms crowd a few tiles
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    states.append(d)
    poses = _stack(states)
    dense = render.Scene.create(m)
    ref = jax.jit(jax.vmap(lambda p: render.render(cam, dense, p, 256, with_depth=True)))(poses)
    ref_rgb, ref_seg, ref_depth = map(np.asarray, ref)
    assert np.all(ref_seg.max((1, 2)) >= 0)

    def check(rgb, seg, depth, who):
        np.testing.assert_array_equal(np.asarray(seg), ref_seg, err_msg=who)
        if depth is not None:
            np.testing.assert_array_equal(np.asarray(depth), ref_depth, err_msg=who)
        if rgb is not None:
            diff = np.abs(np.asarray(rgb, int) - ref_rgb.astype(int))
            assert diff.max() <= 1 and (diff > 0).mean() < 1e-3, (who, diff.max())

    for cfg in (dict(cull_k=4, cull_spill=8), dict(cull_k=3, cull_spill=8)):
        scene = render.Scene.create(m, cull_tile=4, **cfg)
        assert [g[0] for g in scene.culled_groups] == [render.CAPSULE, render.BOX]
        cull = jax.jit(jax.vmap(lambda p: render._cull(cam, scene, p)))(poses)
        cands, spill, over = cull
        ntile = 8 * 9
        assert all(c.shape == (7, ntile, cfg["cull_k"]) for c in cands)
        over = np.asarray(over)
        # the culled caster forced on every world: exact wherever it claims to be
        run = jax.vmap(lambda p, c: render._run(cam, scene, p, 256, True, c))
        seg, depth, rgb = jax.jit(run)(poses, cull)
        ok = ~over
        assert ok.sum() >= 3, over
        np.testing.assert_array_equal(np.asarray(seg)[ok], ref_seg[ok])
        np.testing.assert_array_equal(np.asarray(depth)[ok], ref_depth[ok])
        assert np.abs(np.asarray(render._to_uint8(rgb), int)[ok] - ref_rgb[ok]).max() <= 1
        if cfg["cull_k"] == 3:  # more crowded tiles than spill slots: those worlds go dense
            assert over.any() and not over.all(), over
        else:
            assert not over.any(), over
        # the public entry points: per world (lax.cond), chunked batch (cond per chunk); the
        # crowded config only through the chunked batch, where some chunks fall back (each entry
        # point is one more compile of both casters)
        if cfg["cull_k"] == 4:
            one = jax.jit(lambda p: render.render(cam, scene, p, 256, with_depth=True))
            segonly = jax.jit(lambda p: render.render_seg(cam, scene, p, 256))
            for k in (0, len(states) - 1):
                pk = jax.tree.map(lambda x: x[k], poses)
                rgb, seg, depth = one(pk)
                np.testing.assert_array_equal(np.asarray(seg), ref_seg[k])
                np.testing.assert_array_equal(np.asarray(depth), ref_depth[k])
                assert np.abs(np.asarray(rgb, int) - ref_rgb[k]).max() <= 1
                seg, depth = segonly(pk)
                np.testing.assert_array_equal(np.asarray(seg), ref_seg[k])
                np.testing.assert_array_equal(np.asarray(depth), ref_depth[k])
            # all 7 worlds in one call, seg only
            seg, depth = jax.jit(
                lambda p: render.render_batch(cam, scene, p, 256, 0, seg_only=True)
            )(poses)
            check(None, seg, depth, f"render_batch seg_only {cfg} in one call")
        # 7 worlds in padded chunks of 3
        rgb, seg = jax.jit(lambda p: render.render_batch(cam, scene, p, 256, 3))(poses)
        check(rgb, seg, None, f"render_batch {cfg} worlds/call 3")


def test_tile_culling_is_conservative():
    """No geom that some pixel of a tile shows is left out of that tile's candidates (the test
    behind exactness), on many random Pick states at 16x16 tiles."""
    m = mujoco.MjModel.from_xml_path(PICK_XML)
    cam = render.Camera.create(m, "head_left", 64, 64)
    scene = render.Scene.create(m, cull_tile=16, cull_k=4)
    poses = _stack(_pick_states(m, np.random.default_rng(7), 16))
    ok = jax.jit(jax.vmap(lambda p: render._cull(cam, scene, p, _mask=True)))(poses)
    seg = jax.jit(jax.vmap(lambda p: render.render_seg(cam, render.Scene.create(m), p)[0]))(poses)
    ok, seg = np.asarray(ok), np.asarray(seg)
    compact = {int(g): i for i, g in enumerate(np.asarray(scene.geom_ids))}
    tile_pix = render._tile_layout(64, 64, 16, 1)[0]
    culled = {i for _, s0, n in scene.culled_groups for i in range(s0, s0 + n)}
    shown = 0
    for w in range(seg.shape[0]):
        flat = seg[w].reshape(-1)
        for t, pix in enumerate(tile_pix):
            for g in set(flat[pix].tolist()) - {-1}:
                if compact[g] in culled:
                    shown += 1
                    assert ok[w, t, compact[g]], (w, t, g)
    assert shown > 100
    assert ok[:, :, sorted(culled)].mean() < 0.25  # and it culls
