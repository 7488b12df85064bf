"""Frames/s of the JAX ray-cast camera (dail_jax.sim.render) vs batch size and resolution; prints a table.

    python benchmarks/render.py [--scene assets/pick.xml] [--res 64,256] [--batch 1,8,32]
                                [--block-size 4096] [--shadows] [--compare-mjx 32] [--save out.png]
                                [--cull-tile 16 --cull-k 4 --cull-spill 16 --vs-dense]

Device-agnostic (runs on whatever JAX's default backend is; the device is printed). Worlds are
random joint states computed with CPU MuJoCo kinematics, so only rendering is timed. Compile time
is the first ``jit(vmap(render)).lower().compile()`` per (resolution, batch); ms/call is the median
call after a warm-up one. ``--cull-tile T`` times the tile-culled caster
(``render.Scene.create(cull_tile=T, ...)``, through ``render.render_batch``) and prints how many
worlds exceed its budget; with ``--vs-dense`` the dense caster is timed on the same batch, the two
called in turns. ``--compare-mjx R``
also times ``vmap`` over pixels of ``mujoco.mjx.ray`` for an R x R geom-id image of one world
against this module's ``render_seg`` on the same state (the measurement behind the caster choice).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

import _common  # noqa: F401  first: the checkout on sys.path, XLA's flags before JAX
# isort: split

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from dail_jax.sim import render  # noqa: E402

PICK = os.path.join(_common.ROOT, "assets", "pick.xml")

# Fallback scene (no cylinders: mjx.ray has none) used when assets/pick.xml does not exist.
BENCH_XML = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="m" rgba="0.3 0.35 0.4 1"/></asset>
  <worldbody>
    <light directional="true" dir="0.3 0.2 -1" castshadow="true"/>
    <geom type="plane" size="2 2 0.1" material="m"/>
    <geom type="box" pos="0.6 0 0.2" size="0.3 0.4 0.02" rgba="0.6 0.4 0.2 1"/>
    <body name="arm" pos="0 0 1.0">
      <inertial pos="0 0 0" mass="0.1" diaginertia="1e-3 1e-3 1e-3"/>
      <joint type="hinge" axis="0 0 1" range="-0.5 0.5"/>
      <camera name="head" xyaxes="0 -1 0 0.7 0 0.7" fovy="55"/>
    </body>
    <body pos="0.5 0 0.35"><freejoint/><geom type="sphere" size="0.06" rgba="0.8 0.1 0.1 1"/></body>
    <body pos="0.6 0.1 0.3"><freejoint/><geom type="box" size="0.05 0.03 0.08"/></body>
    <body pos="0.7 -0.1 0.3"><freejoint/><geom type="capsule" size="0.03 0.07"/></body>
    <body pos="0.5 0.2 0.3"><freejoint/><geom type="ellipsoid" size="0.07 0.04 0.03"/></body>
  </worldbody>
</mujoco>
"""


def load(scene: str | None) -> tuple[mujoco.MjModel, str]:
    path = scene or (PICK if os.path.exists(PICK) else None)
    if path is None:
        return mujoco.MjModel.from_xml_string(BENCH_XML), "built-in bench scene"
    if not os.path.exists(path):
        raise SystemExit(f"error: scene file {path!r} not found; pass --scene PATH to an MJCF file")
    return mujoco.MjModel.from_xml_path(path), path


def random_worlds(m: mujoco.MjModel, n: int, seed: int = 0) -> list[mujoco.MjData]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = mujoco.MjData(m)
        d.qpos[:] = m.qpos0
        for j in range(m.njnt):
            a = m.jnt_qposadr[j]
            # int(): a numpy int is never `in` a tuple of mjtJoint members
            if int(m.jnt_type[j]) in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                lo, hi = m.jnt_range[j] if m.jnt_limited[j] else (-0.5, 0.5)
                d.qpos[a] = rng.uniform(lo, hi)
            elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                d.qpos[a : a + 3] += rng.uniform(-0.05, 0.05, 3)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        out.append(d)
    return out


def stack(poses: list[render.Poses]) -> render.Poses:
    return jax.tree.map(lambda *x: jnp.stack(x), *poses)


def timeit_turns(fns, *args, iters: int, min_time: float = 0.5) -> list[float]:
    """Median seconds per call of each of ``fns`` (already warmed up), called in turns: at least
    ``iters`` rounds and ``min_time`` seconds."""
    ts = [[] for _ in fns]
    t0 = time.perf_counter()
    while len(ts[0]) < iters or time.perf_counter() - t0 < min_time:
        for f, t in zip(fns, ts):
            t1 = time.perf_counter()
            jax.block_until_ready(f(*args))
            t.append(time.perf_counter() - t1)
    return [float(np.median(t)) for t in ts] if fns else []


def timeit(fn, *args, iters: int, min_time: float = 0.5) -> float:
    """Seconds per call (after one warm-up call), at least `iters` calls and `min_time` seconds."""
    jax.block_until_ready(fn(*args))
    n, t0 = 0, time.perf_counter()
    while n < iters or time.perf_counter() - t0 < min_time:
        jax.block_until_ready(fn(*args))
        n += 1
    return (time.perf_counter() - t0) / n


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default=None, help="MJCF path (default: assets/pick.xml if present)")
    p.add_argument("--camera", default=None, help="camera name (default: head_left, else camera 0)")
    p.add_argument(
        "--res", type=_common.ints, default="64,256", help="square resolutions, comma-separated"
    )
    p.add_argument(
        "--batch",
        type=_common.ints,
        default=None,
        help="batch sizes (default: 1,8,32 on CPU, 1,64,256,1024 on GPU)",
    )
    p.add_argument(
        "--block-size", type=int, default=4096, help="rays per lax.map block (0 = all pixels)"
    )
    p.add_argument(
        "--worlds-per-call",
        type=int,
        default=0,
        help="render.render_batch: lax.map over chunks of this many worlds (0 = one vmap; "
        "the evaluator uses 32)",
    )
    p.add_argument("--shadows", action="store_true", help="shadow rays for lights with castshadow")
    p.add_argument(
        "--split-groups",
        action=argparse.BooleanOptionalAction,
        default=render.SPLIT_GROUPS,
        help="render.Scene.split_groups: one fused kernel per geom type (the default; "
        "--no-split-groups fuses all types into one kernel)",
    )
    p.add_argument(
        "--cull-tile",
        type=int,
        default=0,
        help="render.Scene.cull_tile: tile culling with tiles of this many pixels square (0 = off, "
        "the dense caster); the batch then goes through render.render_batch, whose lax.cond "
        "between culled and dense is a real branch per call",
    )
    p.add_argument("--cull-k", type=int, default=4, help="render.Scene.cull_k (with --cull-tile)")
    p.add_argument(
        "--cull-spill", type=int, default=16, help="render.Scene.cull_spill (with --cull-tile)"
    )
    p.add_argument(
        "--cull-stats",
        type=int,
        default=0,
        metavar="N",
        help="with --cull-tile: over N random worlds at each --res, print the crowded tiles per "
        "world (more than K candidates of a culled type) for K = 2..8, then exit",
    )
    p.add_argument(
        "--vs-dense",
        action="store_true",
        help="with --cull-tile: also time the dense caster on the same batch, call for call in "
        "turns with the culled one",
    )
    p.add_argument("--seg-only", action="store_true", help="time render_seg (no shading) instead")
    p.add_argument("--iters", type=int, default=3)
    p.add_argument(
        "--max-pixels",
        type=float,
        default=None,
        help="skip (res, batch) with more total pixels than this (default 3e6 CPU, 1e9 GPU)",
    )
    p.add_argument(
        "--compare-mjx",
        type=int,
        default=0,
        metavar="R",
        help="also time vmap(mjx.ray) over an R x R image of one world (0 = off)",
    )
    p.add_argument(
        "--save", default=None, help="write world 0's RGB at the largest resolution as PNG"
    )
    a = p.parse_args()

    dev = jax.devices()[0]
    on_cpu = dev.platform == "cpu"
    batches = a.batch or ([1, 8, 32] if on_cpu else [1, 64, 256, 1024])
    res = a.res
    max_pix = a.max_pixels or (3e6 if on_cpu else 1e9)
    m, scene_name = load(a.scene)
    cam_name = a.camera or (
        "head_left" if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "head_left") >= 0 else 0
    )
    try:
        scene = render.Scene.create(
            m,
            shadows=a.shadows,
            split_groups=a.split_groups,
            cull_tile=a.cull_tile,
            cull_k=a.cull_k,
            cull_spill=a.cull_spill,
        )
        cams = {r: render.Camera.create(m, cam_name, r, r) for r in res}
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    block = a.block_size or None

    print(
        f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, {os.cpu_count()} CPU cores"
    )
    print(
        f"scene: {scene_name}; camera {cam_name!r}; {scene.ngeom} visible geoms "
        f"{[(render._TYPE_NAMES[t], n) for t, _, n in scene.groups]}; lights {scene.light_kind}; "
        f"shadows {'on' if a.shadows else 'off'}; groups {'split' if a.split_groups else 'fused'}; block {block}; worlds/call {a.worlds_per_call or 'all'}; {'seg only' if a.seg_only else 'rgb+seg'}"
    )
    if a.cull_tile:
        print(
            f"tile culling: {a.cull_tile}x{a.cull_tile} px tiles, K={a.cull_k} candidates per tile "
            f"for {[(render._TYPE_NAMES[t], n) for t, _, n in scene.culled_groups]}, up to "
            f"{a.cull_spill} crowded tiles per world cast densely"
        )
    if a.cull_tile and a.cull_stats:
        cull_stats(m, scene, cams, a.cull_stats)
        return
    worlds = random_worlds(m, max(batches))
    poses = [render.Poses.from_data(d) for d in worlds]

    casters = [("culled" if a.cull_tile else "dense", scene)]
    if a.cull_tile and a.vs_dense:
        casters.append(("dense", scene.replace(cull_tile=0)))
    rows = []
    for r in res:
        cam = cams[r]
        for b in batches:
            if r * r * b > max_pix:
                rows.append((r, b, "", None, None, None))
                continue
            batch = stack(poses[:b])
            if a.cull_tile:
                over = np.asarray(
                    jax.jit(jax.vmap(lambda pz: render._cull(cam, scene, pz)[2]))(batch)
                )
                w = a.worlds_per_call or b
                nc = -(-b // w)
                pad = np.concatenate([over, np.repeat(over[:1], nc * w - b)])
                dense_calls = int(pad.reshape(w, nc).any(0).sum())
                print(
                    f"  {r}x{r} batch {b}: {over.mean():.1%} of worlds over the culling budget; "
                    f"{dense_calls} of {nc} calls cast densely",
                    flush=True,
                )
            done = []
            for name, sc in casters:
                label = "" if name == "dense" else " " + name
                if a.seg_only:
                    one = lambda c, pz, sc=sc: render.render_seg(c, sc, pz, block)
                else:
                    one = lambda c, pz, sc=sc: render.render(c, sc, pz, block)
                if a.worlds_per_call or sc.cull_tile:
                    fn = jax.jit(
                        lambda c, pz, sc=sc: render.render_batch(
                            c, sc, pz, block, a.worlds_per_call, seg_only=a.seg_only
                        )
                    )
                else:
                    fn = jax.jit(jax.vmap(one, in_axes=(None, 0)))
                try:
                    t0 = time.perf_counter()
                    compiled = fn.lower(cam, batch).compile()
                    tc = time.perf_counter() - t0
                    # printed before the first call: a row cut by a time limit still says
                    # whether the compile or the run took the time
                    print(f"  {r}x{r} batch {b}{label}: compiled in {tc:.1f}s", flush=True)
                    jax.block_until_ready(compiled(cam, batch))
                except Exception as e:  # e.g. out of device memory: report the row, go on
                    msg = str(e).splitlines()[0][:120]
                    print(f"  {r}x{r} batch {b}{label}: failed: {msg}", flush=True)
                    rows.append((r, b, name, None, None, msg))
                    continue
                done.append((name, label, tc, compiled))
            # the casters of one row take turns call by call (A B A B ...): a drift of the
            # machine's speed hits both alike; the median call is reported
            times = timeit_turns([c for *_, c in done], cam, batch, iters=a.iters)
            for (name, label, tc, _), dt in zip(done, times):
                rows.append((r, b, name, tc, dt, b / dt))
                print(
                    f"  {r}x{r} batch {b}{label}: compile {tc:.1f}s, {dt * 1e3:.2f} ms/call, {b / dt:,.0f} frames/s",
                    flush=True,
                )

    col = "| caster " if a.cull_tile else ""
    print(f"\n| resolution | batch {col}| compile s | ms / batch | frames/s |")
    print("|---|---|" + ("---|" if a.cull_tile else "") + "---|---|---|")
    for r, b, name, tc, dt, fps in rows:
        c = f"| {name} " if a.cull_tile else ""
        if tc is None:
            print(f"| {r}x{r} | {b} {c}| {fps or 'skipped (> --max-pixels)'} | | |")
        else:
            print(f"| {r}x{r} | {b} {c}| {tc:.1f} | {dt * 1e3:.2f} | {fps:,.0f} |")

    if a.compare_mjx:
        compare_mjx(m, worlds[0], cam_name, a.compare_mjx, scene, block, a.iters)

    if a.save:
        r = max(res)
        rgb, _ = jax.jit(lambda pz: render.render(cams[r], scene, pz, block))(poses[0])
        import imageio.v3 as iio

        d = os.path.dirname(os.path.abspath(a.save))
        with tempfile.NamedTemporaryFile(dir=d, suffix=".png", delete=False) as f:
            tmp = f.name
        iio.imwrite(tmp, np.asarray(rgb), extension=".png")
        os.replace(tmp, a.save)
        print(f"wrote {a.save}")


def cull_stats(m, scene, cams, n):
    """Crowded tiles per world vs K (the choice of cull_k and cull_spill), n random worlds."""
    batch = stack([render.Poses.from_data(d) for d in random_worlds(m, n, seed=1)])
    groups = scene.culled_groups or tuple(g for g in scene.groups if g[0] != render.PLANE)
    print(
        f"\ncrowded tiles per world over {n} random worlds, {scene.cull_tile}x{scene.cull_tile} px tiles"
    )
    print("| resolution | tiles | K | geom tests per ray (culled) | crowded p50 | p99 | max |")
    print("|---|---|---|---|---|---|---|")
    for r, cam in cams.items():
        ok = np.asarray(
            jax.jit(jax.vmap(lambda pz: render._cull(cam, scene, pz, _mask=True)))(batch)
        )
        counts = [ok[:, :, s0 : s0 + k].sum(-1) for _, s0, k in groups]
        for k in range(2, 9):
            crowded = np.any([c > k for c in counts], axis=0).sum(-1)
            tests = scene.ngeom - sum(g[2] - min(k, g[2]) for g in groups)
            p50, p99 = np.percentile(crowded, [50, 99])
            print(
                f"| {r}x{r} | {ok.shape[1]} | {k} | {tests} | {p50:.0f} | {p99:.0f} | {crowded.max()} |"
            )


def compare_mjx(m, d_cpu, cam_name, r, scene, block, iters):
    """vmap over pixels of mjx.ray (one world) vs render_seg, same state, same pixel rays."""
    from mujoco import mjx

    if m.nmat == 0:
        print(
            "\nmjx.ray comparison skipped: mujoco-mjx 3.17 mjx.ray raises on a model without <material>"
        )
        return
    mx = mjx.put_model(m)
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(d_cpu.qpos, jnp.float32))
    dx = jax.jit(lambda d: mjx.camlight(mx, mjx.kinematics(mx, d)))(dx)
    cam = render.Camera.create(m, cam_name, r, r)
    geomgroup = tuple(render.VISUAL_GEOMGROUP)

    def mjx_seg(d):
        pos, mat = d.cam_xpos[cam.cam_id], d.cam_xmat[cam.cam_id]
        vecs = cam.dirs @ mat.T
        dist, gid = jax.vmap(lambda v: mjx.ray(mx, d, pos, v, geomgroup))(vecs)
        return gid.reshape(r, r), dist.reshape(r, r)

    ours = lambda d: render.render_seg(cam, scene, d, block)
    res = {}
    for name, f in (("vmap(mjx.ray)", mjx_seg), ("render_seg (fused)", ours)):
        g = jax.jit(f)
        t0 = time.perf_counter()
        c = g.lower(dx).compile()
        tc = time.perf_counter() - t0
        dt = timeit(c, dx, iters=iters)
        res[name] = (tc, dt, np.asarray(c(dx)[0]))
    agree = np.mean(res["vmap(mjx.ray)"][2] == res["render_seg (fused)"][2])
    print(
        f"\nmjx.ray comparison, one world, {r}x{r} geom-id image (ids agree on {agree:.2%} of pixels;"
        " mjx.ray has no cylinders):"
    )
    print("| method | compile s | ms / frame | frames/s |")
    print("|---|---|---|---|")
    for name, (tc, dt, _) in res.items():
        print(f"| {name} | {tc:.1f} | {dt * 1e3:.2f} | {1 / dt:,.1f} |")


if __name__ == "__main__":
    main()
