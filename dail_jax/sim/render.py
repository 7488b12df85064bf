"""Batched ray-cast camera in pure JAX: RGB, geom-id segmentation and depth from any MuJoCo camera.

Why a fused analytic caster and not ``vmap(mujoco.mjx.ray)``: ``mjx.ray`` maps the ray into every
geom's frame with per-ray vmaps and one argmin over a concatenation of per-type results, has no
cylinder, and (mujoco-mjx 3.17) raises on a model without ``<material>``. Here every pixel ray of a
block is tested against all visible geoms of one type as a dense ``[rays x geoms]`` elementwise
expression, and the nearest hit is found with ONE integer ``min`` over keys that pack the distance's
float bits with the geom index (no argmin + gather). XLA fuses the intersection arithmetic into
the reduction, so nothing of size ``rays x geoms`` need be written to memory. Measured on the
2-core CPU, Pick scene, one world, 64x64 geom-id image (``benchmarks/render.py --compare-mjx 64``,
docs/RENDER.md): 2.07 ms/frame here vs 4.85 ms for ``vmap`` over pixels of ``mjx.ray``, with a
shorter compile; it also draws cylinders and needs no ``<material>``, hence the choice.
``Scene.create(cull_tile=T)`` (off by default) tests each T x T pixel tile only against the geoms
a conservative frustum test leaves it, with the same pixels (docs/RENDER.md "Tile culling").

Conventions (MuJoCo's exactly, so that ``seg`` equals ``mujoco.mj_ray`` through pixel centres):
the camera looks along its frame's -z axis, +y is image up, +x image right; ``cam_fovy`` is the
vertical field of view and the horizontal extent follows the aspect ratio ``width/height``.
Row 0 of the image is the top. Pixel (i, j) is the ray through its centre:
``x = (2(j+0.5)/W - 1) tan(fovy/2) W/H``, ``y = (1 - 2(i+0.5)/H) tan(fovy/2)``, ``z = -1``.

Visibility follows ``mj_ray``: a geom is skipped if its alpha (the material's alpha when it has a
material) is 0, if its group is off in ``geomgroup`` (planes are never skipped by group, as in
``mj_ray``), or, with ``flg_static=False``, if it is on the world body. Alpha in (0, 1) is drawn
opaque. Colour follows ``mjv``: the material's rgba unless the geom's rgba is not the default
(0.5, 0.5, 0.5, 1). Shading is the classic OpenGL model MuJoCo renders with: emission + per light
(headlight included) attenuation * spot * (ambient + diffuse * max(n.l, 0) + Blinn-Phong
specular), with optional hard shadows by shadow rays for lights with ``castshadow``. Not modelled:
textures, reflections, fog/haze, skybox (background is a constant colour), meshes, height fields.
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

# MuJoCo geom type codes (mjtGeom).
PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH = range(8)
_SUPPORTED = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)
_TYPE_NAMES = {
    PLANE: "plane",
    HFIELD: "hfield",
    SPHERE: "sphere",
    CAPSULE: "capsule",
    ELLIPSOID: "ellipsoid",
    CYLINDER: "cylinder",
    BOX: "box",
    MESH: "mesh",
}
_MINVAL = 1e-15  # mjMINVAL
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
_INF = jnp.inf
# MuJoCo's default visual geom groups (mjvOption.geomgroup): groups 0-2 drawn, 3-5 hidden.
VISUAL_GEOMGROUP = (1, 1, 1, 0, 0, 0)
# Scene.split_groups' default, the one place every caller (evaluator, benchmarks) reads it from:
# on an H200 the 1,024-world camera compiled in 1.9 s split vs 6.2 s fused at the same frames/s
SPLIT_GROUPS = True


def _name_or_id(mj_model, obj: int, key, what: str) -> int:
    if isinstance(key, (int, np.integer)):
        n = {mujoco.mjtObj.mjOBJ_CAMERA: mj_model.ncam}[obj]
        if not 0 <= key < n:
            raise ValueError(f"{what} id {key} out of range: the model has {n} {what}s")
        return int(key)
    idx = mujoco.mj_name2id(mj_model, obj, key)
    if idx < 0:
        names = [mujoco.mj_id2name(mj_model, obj, i) for i in range(mj_model.ncam)]
        raise ValueError(f"no {what} named {key!r} in the model; it has {names}")
    return idx


@struct.dataclass
class Camera:
    """Pixel rays of one model camera at one resolution (precomputed once; a pytree of constants).

    ``dirs`` are unit ray directions in the camera frame, one row per pixel in row-major order
    (top row first). The world pose comes from ``data.cam_xpos`` / ``data.cam_xmat`` at render
    time, so body-attached cameras move with their body.
    """

    dirs: jax.Array  # (H*W, 3) float32
    cam_id: int = struct.field(pytree_node=False)
    height: int = struct.field(pytree_node=False)
    width: int = struct.field(pytree_node=False)

    @classmethod
    def create(
        cls, mj_model: mujoco.MjModel, camera: int | str, height: int, width: int
    ) -> "Camera":
        cam_id = _name_or_id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera, "camera")
        if height < 1 or width < 1:
            raise ValueError(f"image size must be positive, got height={height} width={width}")
        if mj_model.cam_projection[cam_id] != 0:
            raise ValueError(
                f"camera {camera!r} is orthographic; only perspective cameras are supported"
            )
        if np.any(mj_model.cam_sensorsize[cam_id] > 0):
            raise ValueError(
                f"camera {camera!r} uses sensorsize/focal intrinsics; use fovy instead"
            )
        return cls(
            dirs=jnp.asarray(pixel_dirs(float(mj_model.cam_fovy[cam_id]), height, width)),
            cam_id=cam_id,
            height=int(height),
            width=int(width),
        )


def pixel_dirs(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Unit camera-frame directions through pixel centres, (H*W, 3), MuJoCo camera convention."""
    half_h = math.tan(math.radians(fovy_deg) / 2.0)
    half_w = half_h * width / height
    x = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * half_w
    y = (1.0 - 2.0 * (np.arange(height) + 0.5) / height) * half_h
    xx, yy = np.meshgrid(x, y)  # (H, W), row = image row
    d = np.stack([xx, yy, -np.ones_like(xx)], axis=-1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


@struct.dataclass
class Scene:
    """Static table of the visible geoms and lights of a model, grouped by geom type.

    Built once from the ``MjModel``; geoms that can never be seen (alpha 0, hidden group) are
    dropped here, so the per-pixel loop only tests geoms that matter. Array fields are pytree
    leaves (so colours could be randomised per world); the grouping is static.
    """

    geom_ids: jax.Array  # (K,) int32 model geom ids, ordered by group
    size: jax.Array  # (K, 3)
    rgb: jax.Array  # (K, 3) base colour
    emission: jax.Array  # (K,)
    specular: jax.Array  # (K,)
    shininess: jax.Array  # (K,) OpenGL exponent (128 * MuJoCo shininess)
    light_body: jax.Array  # (L,) int32
    light_pos: jax.Array  # (L, 3) in body frame
    light_dir: jax.Array  # (L, 3) in body frame
    light_ambient: jax.Array
    light_diffuse: jax.Array
    light_specular: jax.Array
    light_attenuation: jax.Array  # (L, 3)
    light_cos_cutoff: jax.Array  # (L,)
    light_exponent: jax.Array  # (L,)
    head_ambient: jax.Array  # (3,)
    head_diffuse: jax.Array
    head_specular: jax.Array
    background: jax.Array  # (3,) float in [0, 1]
    groups: tuple = struct.field(pytree_node=False)  # ((geom type, start, count), ...)
    light_kind: tuple = struct.field(pytree_node=False)  # per light: "dir" | "spot" | "point"
    light_shadow: tuple = struct.field(
        pytree_node=False
    )  # per light: bool (shadows on & castshadow)
    headlight: bool = struct.field(pytree_node=False)
    index_bits: int = struct.field(pytree_node=False)
    shadow_bias: float = struct.field(pytree_node=False)
    # One fusion per geom type instead of one for all (an optimization barrier on each type's
    # nearest hit). Why: on an H100 XLA reported a "very slow compile" of the fused nearest-hit
    # reduction; split compiles faster at the same speed (SPLIT_GROUPS, docs/RENDER.md). Same
    # pixels either way (integer min).
    split_groups: bool = struct.field(pytree_node=False, default=SPLIT_GROUPS)
    # Tile culling (``cull_tile`` px square tiles, 0 = off: every ray against every geom). Per
    # geom a conservative bound for the tile-frustum test: support along a unit n is
    # sum_k |n . axis_k| * cull_ext[k] + cull_rad (box/ellipsoid: half-sizes; capsule/cylinder:
    # the swept sphere of its axis segment; sphere: its radius).
    cull_ext: jax.Array | None = None  # (K, 3)
    cull_rad: jax.Array | None = None  # (K,)
    cull_tile: int = struct.field(pytree_node=False, default=0)
    cull_k: int = struct.field(pytree_node=False, default=4)
    cull_spill: int = struct.field(pytree_node=False, default=16)

    @classmethod
    def create(
        cls,
        mj_model: mujoco.MjModel,
        geomgroup: Sequence[int] | None = VISUAL_GEOMGROUP,
        flg_static: bool = True,
        shadows: bool = False,
        background: Sequence[float] = (0.0, 0.0, 0.0),
        split_groups: bool = SPLIT_GROUPS,
        cull_tile: int = 0,
        cull_k: int = 4,
        cull_spill: int = 16,
    ) -> "Scene":
        """``geomgroup``: 6 flags as in ``mj_ray``/``mjvOption`` (None = all groups);
        ``split_groups``: see the field; ``cull_tile`` > 0: tile culling with tiles of that many
        pixels square and at most ``cull_k`` candidates per tile and geom type (see ``_cull``;
        same pixels as the dense caster, 0 = off)."""
        if cull_tile < 0 or cull_spill < 0 or (cull_tile and cull_k < 1):
            raise ValueError(
                "need cull_tile >= 0, cull_k >= 1, cull_spill >= 0; got "
                f"{cull_tile}, {cull_k}, {cull_spill}"
            )
        m = mj_model
        if geomgroup is not None and len(geomgroup) != mujoco.mjNGROUP:
            raise ValueError(f"geomgroup needs {mujoco.mjNGROUP} flags, got {len(geomgroup)}")
        keep = []
        for g in range(m.ngeom):
            mat = m.geom_matid[g]
            alpha = m.mat_rgba[mat, 3] if mat >= 0 else m.geom_rgba[g, 3]
            if alpha == 0:
                continue
            if not flg_static and m.geom_bodyid[g] == 0:
                continue
            gtype = int(m.geom_type[g])
            if geomgroup is not None and gtype not in (PLANE, HFIELD):
                if not geomgroup[min(mujoco.mjNGROUP - 1, max(0, int(m.geom_group[g])))]:
                    continue
            if gtype not in _SUPPORTED:
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"
                raise ValueError(
                    f"geom {name!r} is a {_TYPE_NAMES.get(gtype, gtype)}; the JAX camera draws "
                    "primitives only: use a primitive or put it in a group hidden by geomgroup"
                )
            keep.append(g)
        groups, ids, start = [], [], 0
        for t in _SUPPORTED:
            of_t = [g for g in keep if m.geom_type[g] == t]
            if of_t:
                groups.append((t, start, len(of_t)))
                ids += of_t
                start += len(of_t)
        ids = np.asarray(ids, np.int32)

        rgb, emission, specular, shininess = [], [], [], []
        for g in ids:
            mat = m.geom_matid[g]
            rgba = m.geom_rgba[g]
            if mat >= 0:
                col = rgba if np.any(rgba != _DEFAULT_RGBA) else m.mat_rgba[mat]
                emission.append(m.mat_emission[mat])
                specular.append(m.mat_specular[mat])
                shininess.append(m.mat_shininess[mat])
            else:  # mjv's defaults for a geom without material
                col = rgba
                emission.append(0.0)
                specular.append(0.5)
                shininess.append(0.5)
            rgb.append(col[:3])
        ext, rad = np.zeros((len(ids), 3), np.float32), np.zeros(len(ids), np.float32)
        for i, g in enumerate(ids):
            t, sz = int(m.geom_type[g]), m.geom_size[g]
            if t in (BOX, ELLIPSOID):
                ext[i] = sz
            elif t in (CAPSULE, CYLINDER):
                ext[i, 2], rad[i] = sz[1], sz[0]
            elif t == SPHERE:
                rad[i] = sz[0]

        lights = [i for i in range(m.nlight) if m.light_active[i]]
        kinds, shadow = [], []
        for i in lights:
            if m.light_mode[i] != 0 and m.light_bodyid[i] != 0:
                raise ValueError(
                    f"light {i} uses a tracking mode; the JAX camera supports fixed lights"
                )
            ltype = int(m.light_type[i])
            kinds.append({0: "spot", 1: "dir", 2: "point"}.get(ltype))
            if kinds[-1] is None:
                raise ValueError(
                    f"light {i} has type {ltype} (image light); use spot, point or directional"
                )
            shadow.append(bool(shadows and m.light_castshadow[i]))
        li = np.asarray(lights, np.int32)
        f32 = lambda x, shape=None: jnp.asarray(
            np.asarray(x, np.float32).reshape(shape) if shape else np.asarray(x, np.float32)
        )
        hl = m.vis.headlight
        return cls(
            geom_ids=jnp.asarray(ids),
            size=f32(m.geom_size[ids]).reshape(-1, 3),
            rgb=f32(rgb, (-1, 3)),
            emission=f32(emission),
            specular=f32(specular),
            shininess=f32(np.asarray(shininess) * 128.0),
            light_body=jnp.asarray(m.light_bodyid[li].astype(np.int32)),
            light_pos=f32(m.light_pos[li], (-1, 3)),
            light_dir=f32(m.light_dir[li], (-1, 3)),
            light_ambient=f32(m.light_ambient[li], (-1, 3)),
            light_diffuse=f32(m.light_diffuse[li], (-1, 3)),
            light_specular=f32(m.light_specular[li], (-1, 3)),
            light_attenuation=f32(m.light_attenuation[li], (-1, 3)),
            light_cos_cutoff=f32(np.cos(np.radians(m.light_cutoff[li]))),
            light_exponent=f32(m.light_exponent[li]),
            head_ambient=f32(hl.ambient),
            head_diffuse=f32(hl.diffuse),
            head_specular=f32(hl.specular),
            background=f32(background),
            groups=tuple(groups),
            light_kind=tuple(kinds),
            light_shadow=tuple(shadow),
            headlight=bool(hl.active),
            index_bits=max(1, int(len(ids)).bit_length()),
            shadow_bias=float(5e-4 * max(m.stat.extent, 1e-3)),
            split_groups=bool(split_groups),
            cull_ext=jnp.asarray(ext),
            cull_rad=jnp.asarray(rad),
            cull_tile=int(cull_tile),
            cull_k=int(cull_k),
            cull_spill=int(cull_spill),
        )

    @property
    def ngeom(self) -> int:
        return sum(n for _, _, n in self.groups)

    @property
    def culled_groups(self) -> tuple:
        """The (type, start, count) groups tile culling narrows: bounded types with more than
        ``cull_k`` geoms (planes are unbounded; a smaller group is cast densely)."""
        if not self.cull_tile:
            return ()
        return tuple(g for g in self.groups if g[0] != PLANE and g[2] > self.cull_k)


@struct.dataclass
class Poses:
    """The kinematics the camera reads, as a pytree: lets plain ``mujoco.MjData`` go through jit."""

    geom_xpos: jax.Array
    geom_xmat: jax.Array
    cam_xpos: jax.Array
    cam_xmat: jax.Array
    xpos: jax.Array
    xmat: jax.Array

    @classmethod
    def from_data(cls, data) -> "Poses":
        """From ``mujoco.MjData`` after ``mj_kinematics`` + ``mj_camlight`` (or an ``mjx.Data``)."""
        f = lambda x, shape: jnp.asarray(np.asarray(x, np.float32).reshape(shape))
        return cls(
            geom_xpos=f(data.geom_xpos, (-1, 3)),
            geom_xmat=f(data.geom_xmat, (-1, 3, 3)),
            cam_xpos=f(data.cam_xpos, (-1, 3)),
            cam_xmat=f(data.cam_xmat, (-1, 3, 3)),
            xpos=f(data.xpos, (-1, 3)),
            xmat=f(data.xmat, (-1, 3, 3)),
        )


# ----------------------------------------------------------------------------------------------
# Intersection of rays with geoms in the geom's local frame. Inputs are tuples of broadcastable
# arrays (x, y, z); outputs are distances with +inf for a miss (mj_ray semantics otherwise).


def _quad_near(b, c):
    """Smallest non-negative root of x^2 + 2bx + c = 0 (unit direction), inf if none."""
    det = b * b - c
    sq = jnp.sqrt(jnp.maximum(det, 0.0))
    x0, x1 = -b - sq, -b + sq
    x = jnp.where(x0 >= 0, x0, jnp.where(x1 >= 0, x1, _INF))
    return jnp.where(det < _MINVAL, _INF, x)


def _hit_plane(o, d, size):
    t = -o[2] / jnp.where(d[2] < -_MINVAL, d[2], -1.0)
    px, py = o[0] + t * d[0], o[1] + t * d[1]
    ok = (d[2] < -_MINVAL) & (t >= 0)
    ok &= (size[0] <= 0) | (jnp.abs(px) <= size[0])
    ok &= (size[1] <= 0) | (jnp.abs(py) <= size[1])
    return jnp.where(ok, t, _INF)


def _hit_sphere(o, d, size):
    b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2]
    c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - size[0] * size[0]
    return _quad_near(b, c)


def _hit_ellipsoid(o, d, size):
    s = [1.0 / size[0], 1.0 / size[1], 1.0 / size[2]]
    os_ = [o[k] * s[k] for k in range(3)]
    ds = [d[k] * s[k] for k in range(3)]
    a = ds[0] * ds[0] + ds[1] * ds[1] + ds[2] * ds[2]
    b = (os_[0] * ds[0] + os_[1] * ds[1] + os_[2] * ds[2]) / a
    c = (os_[0] * os_[0] + os_[1] * os_[1] + os_[2] * os_[2] - 1.0) / a
    return _quad_near(b, c)


def _side(o, d, r, h):
    """Round side of a z-axis cylinder of radius r, half-height h."""
    a = d[0] * d[0] + d[1] * d[1]
    ainv = 1.0 / jnp.maximum(a, _MINVAL)
    b = (d[0] * o[0] + d[1] * o[1]) * ainv
    c = (o[0] * o[0] + o[1] * o[1] - r * r) * ainv
    x = _quad_near(b, c)
    x = jnp.where(a < _MINVAL, _INF, x)
    return jnp.where(jnp.abs(o[2] + x * d[2]) <= h, x, _INF)


def _hit_capsule(o, d, size):
    r, h = size[0], size[1]
    x = _side(o, d, r, h)
    bxy = o[0] * d[0] + o[1] * d[1]
    cxy = o[0] * o[0] + o[1] * o[1] - r * r
    for sgn in (1.0, -1.0):  # top (z >= h) and bottom (z <= -h) half-spheres
        oz = o[2] - sgn * h
        b = bxy + oz * d[2]
        det = b * b - (cxy + oz * oz)
        sq = jnp.sqrt(jnp.maximum(det, 0.0))
        for root in (-b - sq, -b + sq):
            ok = (det >= _MINVAL) & (root >= 0) & (sgn * (oz + root * d[2]) >= 0)
            x = jnp.where(ok & (root < x), root, x)
    return x


def _hit_cylinder(o, d, size):
    r, h = size[0], size[1]
    x = _side(o, d, r, h)
    dz = jnp.where(jnp.abs(d[2]) > _MINVAL, d[2], _MINVAL)
    for sgn in (1.0, -1.0):
        t = (sgn * h - o[2]) / dz
        px, py = o[0] + t * d[0], o[1] + t * d[1]
        ok = (jnp.abs(d[2]) > _MINVAL) & (t >= 0) & (px * px + py * py <= r * r)
        x = jnp.where(ok & (t < x), t, x)
    return x


def _hit_box(o, d, size):
    tnear, tfar = -_INF, _INF
    for k in range(3):
        dk = jnp.where(jnp.abs(d[k]) > _MINVAL, d[k], _MINVAL)
        inv = 1.0 / dk
        t1 = (-size[k] - o[k]) * inv
        t2 = (size[k] - o[k]) * inv
        tnear = jnp.maximum(tnear, jnp.minimum(t1, t2))
        tfar = jnp.minimum(tfar, jnp.maximum(t1, t2))
    hit = (tnear <= tfar) & (tfar >= 0)
    return jnp.where(hit, jnp.where(tnear >= 0, tnear, tfar), _INF)


_HIT = {
    PLANE: _hit_plane,
    SPHERE: _hit_sphere,
    CAPSULE: _hit_capsule,
    ELLIPSOID: _hit_ellipsoid,
    CYLINDER: _hit_cylinder,
    BOX: _hit_box,
}


def _local_rays(origin, dirs, pos, mat):
    """Rays in the frames of n geoms. origin (3,) or (B,3); dirs (B,3); pos (n,3); mat (n,3,3).

    Written as broadcast multiply-adds (not einsum) so XLA fuses it into the intersection and the
    reduction instead of materialising a (B, n, 3) GEMM output.
    """
    rel = origin[..., None, :] - pos  # (n,3) or (B,n,3)
    o = tuple(
        rel[..., 0] * mat[:, 0, k] + rel[..., 1] * mat[:, 1, k] + rel[..., 2] * mat[:, 2, k]
        for k in range(3)
    )
    dx, dy, dz = dirs[:, None, 0], dirs[:, None, 1], dirs[:, None, 2]
    d = tuple(dx * mat[:, 0, k] + dy * mat[:, 1, k] + dz * mat[:, 2, k] for k in range(3))
    return o, d


def _group_dists(scene: Scene, gpos, gmat, origin, dirs):
    """Yields (start, count, dist (B, n)) per geom-type group."""
    for t, start, n in scene.groups:
        pos, mat = gpos[start : start + n], gmat[start : start + n]
        size = tuple(scene.size[start : start + n, k] for k in range(3))
        if t == SPHERE:  # rotation invariant: skip the frame change
            rel = origin[..., None, :] - pos
            o = tuple(rel[..., k] for k in range(3))
            d = tuple(dirs[:, None, k] for k in range(3))
        else:
            o, d = _local_rays(origin, dirs, pos, mat)
        yield start, n, _HIT[t](o, d, size)


def _min_over_groups(scene: Scene, per_group):
    """Elementwise min of the per-type reductions in ``per_group`` (None if there are none); with
    ``scene.split_groups`` each is behind an optimization barrier, so no fusion spans two types."""
    out = None
    for m in per_group:
        if scene.split_groups:
            m = jax.lax.optimization_barrier(m)
        out = m if out is None else jnp.minimum(out, m)
    return out


def _tile_dists(t, pos, mat, size, origin, dirs):
    """``_group_dists`` for one group against per-tile candidates: pos (T, K, 3), mat (T, K, 3, 3),
    size 3 x (T, K), origin (3,), dirs (T, P, 3) -> dist (T, K, P) (rays minor). The same
    arithmetic, in the same order, as the dense ``[rays x geoms]`` expression, so each
    (ray, geom) distance is the same float."""
    rel = origin - pos  # (T, K, 3)
    size = tuple(s[:, :, None] for s in size)
    if t == SPHERE:
        o = tuple(rel[:, :, None, k] for k in range(3))
        d = tuple(dirs[:, None, :, k] for k in range(3))
    else:
        o = tuple(
            (
                rel[..., 0] * mat[..., 0, k]
                + rel[..., 1] * mat[..., 1, k]
                + rel[..., 2] * mat[..., 2, k]
            )[:, :, None]
            for k in range(3)
        )
        dx, dy, dz = dirs[:, None, :, 0], dirs[:, None, :, 1], dirs[:, None, :, 2]
        m = mat[:, :, None]
        d = tuple(dx * m[..., 0, k] + dy * m[..., 1, k] + dz * m[..., 2, k] for k in range(3))
    return _HIT[t](o, d, size)


def _key_bits(scene: Scene):
    """(index mask, distance mask, miss key) of the nearest-hit keys: the low ``index_bits`` hold
    the geom index, the rest the float bits of t; a miss is +inf's bits with the index cleared."""
    mask = (1 << scene.index_bits) - 1
    return mask, jnp.int32(0x7FFFFFFF & ~mask), jnp.int32(0x7F800000 & ~mask)


def _nearest_key(scene: Scene, gpos, gmat, origin, dirs, cands=None):
    """Nearest-hit key per ray (B,) int32 (``_decode`` gives t, compact geom index, hit).

    One integer min over keys = float bits of t with the low ``index_bits`` replaced by the geom
    index: non-negative floats order like their bit patterns, so this is argmin and min at once
    (t loses the low mantissa bits, i.e. relative error < 2**(index_bits-23)).

    ``cands`` (tile culling): one (T, K) int32 array of group-local geom indices per group of
    ``scene.culled_groups``, the rays being T tiles of B/T rays each, in order; those groups are
    tested only against their tile's K candidates, the other groups densely.
    """
    _, keep, miss = _key_bits(scene)
    culled = dict(zip(scene.culled_groups, cands)) if cands is not None else {}

    def keys():
        dense = scene.replace(groups=tuple(g for g in scene.groups if g not in culled))
        for start, n, dist in _group_dists(dense, gpos, gmat, origin, dirs):
            bits = jax.lax.bitcast_convert_type(dist.astype(jnp.float32), jnp.int32)
            yield jnp.min((bits & keep) | (start + jnp.arange(n, dtype=jnp.int32)), axis=-1)
        for (t, start, n), cand in culled.items():
            nt = cand.shape[0]
            pos, mat = gpos[start : start + n][cand], gmat[start : start + n][cand]
            size = tuple(scene.size[start : start + n, k][cand] for k in range(3))
            dist = _tile_dists(t, pos, mat, size, origin, dirs.reshape(nt, -1, 3))
            bits = jax.lax.bitcast_convert_type(dist.astype(jnp.float32), jnp.int32)
            yield jnp.min((bits & keep) | (start + cand)[:, :, None], axis=1).reshape(-1)

    best = _min_over_groups(scene, keys())
    if best is None:
        best = jnp.full(dirs.shape[:1], miss)
    return best


def _decode(scene: Scene, best):
    """(t, compact geom index, hit) of nearest-hit keys (``_nearest_key``)."""
    mask, keep, miss = _key_bits(scene)
    hit = best < miss
    t = jax.lax.bitcast_convert_type(best & keep, jnp.float32)
    return t, best & mask, hit


def _nearest(scene: Scene, gpos, gmat, origin, dirs, cands=None):
    """Nearest hit per ray: (t (B,), compact geom index (B,), hit (B,)); see ``_nearest_key``."""
    return _decode(scene, _nearest_key(scene, gpos, gmat, origin, dirs, cands))


def _occluded(scene: Scene, gpos, gmat, origin, dirs, max_t):
    """Any geom hit strictly before max_t along each ray (shadow rays)."""
    tmin = _min_over_groups(
        scene,
        (jnp.min(dist, axis=-1) for _, _, dist in _group_dists(scene, gpos, gmat, origin, dirs)),
    )
    return jnp.zeros(dirs.shape[:1], bool) if tmin is None else tmin < max_t


def _rot(mat, v):
    """mat @ v for (..., 3, 3) x (..., 3) as multiply-adds (fusible; no tiny batched GEMM on GPU)."""
    return jnp.stack(
        [
            mat[..., j, 0] * v[..., 0] + mat[..., j, 1] * v[..., 1] + mat[..., j, 2] * v[..., 2]
            for j in range(3)
        ],
        -1,
    )


def _rotT(mat, v):
    """mat^T @ v, as ``_rot``."""
    return jnp.stack(
        [
            mat[..., 0, k] * v[..., 0] + mat[..., 1, k] * v[..., 1] + mat[..., 2, k] * v[..., 2]
            for k in range(3)
        ],
        -1,
    )


def _normals(scene: Scene, idx, p, gpos, gmat):
    """World-frame unit normals at world points p (B,3) on compact geoms idx (B,)."""
    pos, mat, size = gpos[idx], gmat[idx], scene.size[idx]
    rel = p - pos
    q = _rotT(mat, rel)  # R^T (p - pos)
    gtype = jnp.zeros(idx.shape, jnp.int32)
    for t, start, n in scene.groups:
        gtype = jnp.where((idx >= start) & (idx < start + n), t, gtype)
    zero = jnp.zeros_like(q[:, 0])
    one = jnp.ones_like(zero)
    qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
    s0, s1 = size[:, 0], size[:, 1]
    n_plane = jnp.stack([zero, zero, one], -1)
    n_sphere = q
    n_ell = q / jnp.maximum(size * size, _MINVAL)
    n_caps = jnp.stack([qx, qy, qz - jnp.clip(qz, -s1, s1)], -1)
    rho = jnp.sqrt(qx * qx + qy * qy)
    on_cap = (jnp.abs(qz) - s1) > (rho - s0)
    n_cyl = jnp.where(
        on_cap[:, None], jnp.stack([zero, zero, jnp.sign(qz)], -1), jnp.stack([qx, qy, zero], -1)
    )
    ratio = jnp.abs(q) / jnp.maximum(size, _MINVAL)
    ax = jnp.argmax(ratio, axis=-1)
    n_box = jax.nn.one_hot(ax, 3, dtype=q.dtype) * jnp.sign(q)
    nl = n_plane
    present = {t for t, _, _ in scene.groups}
    for t, v in (
        (SPHERE, n_sphere),
        (ELLIPSOID, n_ell),
        (CAPSULE, n_caps),
        (CYLINDER, n_cyl),
        (BOX, n_box),
    ):
        if t in present:  # a type without geoms is never selected: skip its arithmetic
            nl = jnp.where((gtype == t)[:, None], v, nl)
    n = _rot(mat, nl)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _gather_poses(scene: Scene, data):
    gpos = jnp.asarray(data.geom_xpos)[scene.geom_ids].astype(jnp.float32)
    gmat = jnp.asarray(data.geom_xmat).reshape(-1, 3, 3)[scene.geom_ids].astype(jnp.float32)
    return gpos, gmat


def _cam_pose(cam: Camera, data):
    pos = jnp.asarray(data.cam_xpos)[cam.cam_id].astype(jnp.float32)
    mat = jnp.asarray(data.cam_xmat).reshape(-1, 3, 3)[cam.cam_id].astype(jnp.float32)
    return pos, mat


def _light_poses(scene: Scene, data):
    if not scene.light_kind:
        return None, None
    xpos = jnp.asarray(data.xpos)[scene.light_body].astype(jnp.float32)
    xmat = jnp.asarray(data.xmat).reshape(-1, 3, 3)[scene.light_body].astype(jnp.float32)
    lpos = xpos + jnp.einsum("ljk,lk->lj", xmat, scene.light_pos)
    ldir = jnp.einsum("ljk,lk->lj", xmat, scene.light_dir)
    ldir = ldir / jnp.maximum(jnp.linalg.norm(ldir, axis=-1, keepdims=True), 1e-12)
    return lpos, ldir


def _shade(scene: Scene, idx, hit, p, n, view, gpos, gmat, lpos, ldir, cam_z):
    """Classic OpenGL lighting per ray; returns float rgb (B,3) in [0, 1]."""
    base = scene.rgb[idx]
    spec_m = scene.specular[idx][:, None]
    shin = scene.shininess[idx][:, None]
    col = scene.emission[idx][:, None] * base

    def add(col, lvec, amb, dif, spe, factor, lit):
        ndl = jnp.sum(n * lvec, -1, keepdims=True)
        h = lvec + view
        h = h / jnp.maximum(jnp.linalg.norm(h, axis=-1, keepdims=True), 1e-12)
        ndh = jnp.maximum(jnp.sum(n * h, -1, keepdims=True), 0.0)
        spec = jnp.where(ndl > 0, jnp.power(ndh, shin), 0.0) * spec_m * spe
        direct = dif * base * jnp.maximum(ndl, 0.0) + spec
        if lit is not None:
            direct = jnp.where(lit[:, None], direct, 0.0)
        return col + factor * (amb * base + direct)

    if scene.headlight:  # directional, along the camera's viewing direction
        col = add(
            col,
            jnp.broadcast_to(cam_z, p.shape),
            scene.head_ambient,
            scene.head_diffuse,
            scene.head_specular,
            1.0,
            None,
        )
    for i, kind in enumerate(scene.light_kind):
        if kind == "dir":
            lvec = jnp.broadcast_to(-ldir[i], p.shape)
            dist = jnp.full(p.shape[:1], _INF)
            factor = 1.0
        else:
            to_l = lpos[i] - p
            dist = jnp.linalg.norm(to_l, axis=-1)
            lvec = to_l / jnp.maximum(dist, 1e-12)[:, None]
            att = scene.light_attenuation[i]
            factor = 1.0 / jnp.maximum(att[0] + att[1] * dist + att[2] * dist * dist, 1e-12)
            if kind == "spot":
                cosang = -jnp.sum(lvec * ldir[i], -1)
                spot = jnp.where(
                    cosang >= scene.light_cos_cutoff[i],
                    jnp.power(jnp.maximum(cosang, 0.0), scene.light_exponent[i]),
                    0.0,
                )
                factor = factor * spot
            factor = factor[:, None]
        lit = None
        if scene.light_shadow[i]:
            origin = p + scene.shadow_bias * n
            lit = ~_occluded(scene, gpos, gmat, origin, lvec, dist)
        col = add(
            col,
            lvec,
            scene.light_ambient[i],
            scene.light_diffuse[i],
            scene.light_specular[i],
            factor,
            lit,
        )
    return jnp.where(hit[:, None], jnp.clip(col, 0.0, 1.0), scene.background)


def _render_block(cam_pos, cam_mat, scene, gpos, gmat, lpos, ldir, dirs_cam, with_rgb, best=None):
    """seg, depth (and rgb) of a block of camera-frame rays; ``best``: their nearest-hit keys if
    already known (tile culling), else cast here against every geom."""
    dirs = _rot(cam_mat, dirs_cam)  # (B,3) world directions
    if best is None:
        t, idx, hit = _nearest(scene, gpos, gmat, cam_pos, dirs)
    else:
        t, idx, hit = _decode(scene, best)
    seg = jnp.where(hit, scene.geom_ids[idx], -1)
    depth = jnp.where(hit, t, -1.0)
    if not with_rgb:
        return seg, depth
    p = cam_pos + jnp.where(hit, t, 0.0)[:, None] * dirs
    n = _normals(scene, idx, p, gpos, gmat)
    n = jnp.where(jnp.sum(n * dirs, -1, keepdims=True) > 0, -n, n)  # face the viewer
    rgb = _shade(scene, idx, hit, p, n, -dirs, gpos, gmat, lpos, ldir, cam_mat[:, 2])
    return seg, depth, rgb


def _blocks(cam: Camera, block_size: int | None):
    """Camera rays split into equal blocks (padded); bounds memory to block x geoms per world."""
    npix = cam.height * cam.width
    b = npix if not block_size or block_size >= npix else int(block_size)
    nblk = -(-npix // b)
    dirs = cam.dirs
    if nblk * b != npix:
        dirs = jnp.concatenate([dirs, jnp.broadcast_to(dirs[:1], (nblk * b - npix, 3))])
    return dirs.reshape(nblk, b, 3), npix


def _run(cam: Camera, scene: Scene, data, block_size, with_rgb, cands=None):
    """Dense caster (``cands`` None) or the tile-culled one (``cands`` from ``_cull``)."""
    cam_pos, cam_mat = _cam_pose(cam, data)
    gpos, gmat = _gather_poses(scene, data)
    lpos, ldir = _light_poses(scene, data)
    hw = (cam.height, cam.width)
    if cands is not None:
        return _run_tiles(
            cam, scene, block_size, with_rgb, cands, cam_pos, cam_mat, gpos, gmat, lpos, ldir
        )
    blocks, npix = _blocks(cam, block_size)
    fn = lambda d: _render_block(cam_pos, cam_mat, scene, gpos, gmat, lpos, ldir, d, with_rgb)
    out = fn(blocks[0]) if blocks.shape[0] == 1 else jax.lax.map(fn, blocks)
    out = [x.reshape((-1,) + x.shape[(1 if blocks.shape[0] == 1 else 2) :])[:npix] for x in out]
    return [x.reshape(hw + x.shape[1:]) for x in out]


# ----------------------------------------------------------------------------------------------
# Tile culling (Scene.cull_tile > 0). The image is cut into tile x tile pixel squares; per world
# and tile, a geom is a candidate unless a conservative test proves that no pixel-centre ray of
# the tile can hit it (``_cull``); each culled group (``Scene.culled_groups``) is then cast
# against its tile's K = cull_k candidates only, the other groups against all their geoms.
# Tiles with more than K candidates of a group ("crowded") are cast again against every geom,
# up to cull_spill of them per world, and the integer min of the two keys taken (the dense key
# is exact, the culled one can only be larger); a world with more crowded tiles than that is
# cast densely (``jax.lax.cond``). Each (ray, geom) distance is the same float expression as in
# the dense caster and the nearest hit the same integer min, so seg and depth are the dense
# caster's bit for bit.


@functools.lru_cache(maxsize=64)
def _tile_layout(height: int, width: int, tile: int, tiles_per_block: int):
    """Pixel indices of each tile, (T, tile*tile) (edge tiles repeat their last row/column), and
    the same padded to whole blocks: (slot_pix (S, P), slot_tile (S,) tile of each slot, inv (H*W,)
    slot-major position of each pixel)."""
    nty, ntx = -(-height // tile), -(-width // tile)
    r = np.arange(tile)
    rows = np.minimum(np.arange(nty)[:, None] * tile + r, height - 1)  # (nty, tile)
    cols = np.minimum(np.arange(ntx)[:, None] * tile + r, width - 1)  # (ntx, tile)
    pix = rows[:, None, :, None] * width + cols[None, :, None, :]  # (nty, ntx, tile, tile)
    tile_pix = pix.reshape(nty * ntx, tile * tile)
    nt = tile_pix.shape[0]
    tpb = max(1, min(tiles_per_block, nt))
    ns = -(-nt // tpb) * tpb
    slot_tile = np.concatenate([np.arange(nt), np.zeros(ns - nt, np.int64)])
    slot_pix = tile_pix[slot_tile]
    inv = np.zeros(height * width, np.int64)
    flat = tile_pix.reshape(-1)
    inv[flat[::-1]] = np.arange(flat.size)[::-1]  # first occurrence of each pixel
    return tile_pix, slot_pix, slot_tile.astype(np.int32), inv.astype(np.int32), tpb


def _tiles_per_block(scene: Scene, block_size):
    p = scene.cull_tile * scene.cull_tile
    return max(1, int(block_size) // p) if block_size else 1 << 30


def _tile_planes(cam: Camera, tile: int):
    """Per tile: the inward unit normals of its 4 wedge planes (T, 4, 3) and its 4 corner rays
    (T, 4, 3), camera frame, from the tile's own pixel rays (x/(-z) and y/(-z) ranges)."""
    tile_pix = _tile_layout(cam.height, cam.width, tile, 1)[0]
    dirs = cam.dirs[jnp.asarray(tile_pix)]  # (T, P, 3) camera frame, z < 0
    xr, yr = dirs[..., 0] / -dirs[..., 2], dirs[..., 1] / -dirs[..., 2]
    x0, x1, y0, y1 = xr.min(-1), xr.max(-1), yr.min(-1), yr.max(-1)
    z, o = jnp.zeros_like(x0), jnp.ones_like(x0)
    # x + x0 z >= 0, -x - x1 z >= 0, y + y0 z >= 0, -y - y1 z >= 0
    planes = [(o, z, x0), (-o, z, -x1), (z, o, y0), (z, -o, -y1)]
    nrm = jnp.stack([jnp.stack(q, -1) for q in planes], 1)
    corners = jnp.stack([jnp.stack([x, y, -o], -1) for x in (x0, x1) for y in (y0, y1)], 1)
    unit = lambda v: v / jnp.linalg.norm(v, axis=-1, keepdims=True)
    return unit(nrm), unit(corners)


def _dot(a, b):
    """Sum over the last axis of a * b as multiply-adds (fusible; no TF32 dot on a GPU, whose
    1e-3 relative error would meet the culling margin)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _compact(mask, k):
    """The indices of the first k True entries of each row of mask (R, N) -> (R, k) int32 in
    increasing order, 0 where a row has fewer (a cumulative sum and a one-hot sum: no sort)."""
    # lax.cumsum, not jnp.cumsum: jax2onnx (the ONNX export) replaces jnp.cumsum process-wide
    # with a version that refuses a positional axis
    pos = jax.lax.cumsum(mask.astype(jnp.int32), axis=mask.ndim - 1) - 1
    n = mask.shape[-1]
    hit = mask[..., None] & (pos[..., None] == jnp.arange(k, dtype=pos.dtype))  # (R, N, k)
    idx = jnp.where(hit, jnp.arange(n, dtype=jnp.int32)[:, None], 0)
    return jnp.sum(idx, axis=-2, dtype=jnp.int32)


def _cull(cam: Camera, scene: Scene, data, _mask=False):
    """(cands, spill, over): per culled group the tiles' candidates, (T, K) int32 group-local
    indices (all of a tile's candidates when it has at most K, padded with geom 0); the crowded
    tiles (more than K candidates of some group), (V,) tile ids, V = cull_spill, padded with
    tile 0; and ``over``: more than V crowded tiles (the culled cast is not exact, the caller
    casts densely). ``_mask``: return the candidate mask (T, G) instead.

    The test, in the camera frame: a tile's pixel-centre rays lie in the wedge x/(-z) in [x0, x1]
    and the wedge y/(-z) in [y0, y1] (min/max over the tile's own rays), i.e. in 4 half-spaces
    through the camera origin. A geom that a ray of the tile hits (at t >= 0) has a point in all
    4, so its support along each inward unit normal n reaches the plane: n.c + sup(n) >= 0 with
    sup(n) = sum_k |n . a_k| ext_k + rad (``Scene.cull_ext``/``cull_rad``: bounds of the geom,
    axes a_k). A margin of 1e-3 of the geom's distance and size (+1e-6) keeps the test
    conservative for float rounding in this test and in the intersection code (whose false
    hits at grazing rays are orders of magnitude closer).
    """
    nrm, corners = _tile_planes(cam, scene.cull_tile)  # (T, 4, 3) each
    cam_pos, cam_mat = _cam_pose(cam, data)
    gpos, gmat = _gather_poses(scene, data)
    c = _rotT(cam_mat, gpos - cam_pos)  # (G, 3) centres in the camera frame
    axes = [_rotT(cam_mat, gmat[:, :, k]) for k in range(3)]  # 3 x (G, 3), camera frame
    n4 = nrm[:, :, None, :]  # (T, 4, 1, 3)
    ext, rad = scene.cull_ext, scene.cull_rad
    sup = sum(jnp.abs(_dot(n4, axes[k])) * ext[:, k] for k in range(3)) + rad  # (T, 4, G)
    dist_c = jnp.linalg.norm(c, axis=-1)
    margin = 1e-3 * (dist_c + jnp.sum(ext, -1) + rad) + 1e-6
    ok = jnp.all(_dot(n4, c) + sup + margin >= 0, axis=1)  # (T, G)
    # capsules/cylinders (a segment of half-length h along local z, swept by radius r): the
    # plane through the camera and the axis has unit normal m; every point x of the tile's
    # cone has |m.x| >= alpha |x| (alpha: the corner rays' least |m . corner|, all on one
    # side), and every point of the geom has |m.x| <= r and |x| >= s_min (its least distance
    # to the camera): alpha s_min > r means no ray of the tile reaches the geom
    a = axes[2]
    mv = jnp.cross(a, c)
    mn = jnp.linalg.norm(mv, axis=-1)
    mv = mv / jnp.maximum(mn, 1e-30)[:, None]
    h = ext[:, 2]
    near = c + jnp.clip(-_dot(c, a), -h, h)[:, None] * a
    s_min = jnp.maximum(jnp.linalg.norm(near, axis=-1) - rad - margin, 0.0)
    cosm = _dot(corners[:, :, None, :], mv)  # (T, 4, G)
    alpha = jnp.maximum(cosm.min(1), -cosm.max(1))  # (T, G)
    seg = np.zeros(scene.ngeom, bool)
    for t, start, n in scene.groups:
        seg[start : start + n] = t in (CAPSULE, CYLINDER)
    apart = (alpha > 0) & (alpha * s_min > rad + margin) & (mn > 1e-4 * (dist_c + 1e-6))
    ok = ok & ~(apart & seg)
    if _mask:
        return ok
    cands, crowded = [], jnp.zeros(ok.shape[:1], bool)
    for _, start, n in scene.culled_groups:
        m = ok[:, start : start + n]
        crowded = crowded | (jnp.sum(m, -1) > scene.cull_k)
        cands.append(_compact(m, scene.cull_k))
    v = min(scene.cull_spill, ok.shape[0])
    spill = _compact(crowded[None], v)[0]
    return tuple(cands), spill, jnp.sum(crowded) > v


def _run_tiles(cam, scene, block_size, with_rgb, cull, cam_pos, cam_mat, gpos, gmat, lpos, ldir):
    cands, spill, _ = cull
    tpb_max = _tiles_per_block(scene, block_size)
    tile_pix, slot_pix, slot_tile, inv, tpb = _tile_layout(
        cam.height, cam.width, scene.cull_tile, tpb_max
    )
    ns, p = slot_pix.shape
    nblk = ns // tpb
    dirs = cam.dirs[jnp.asarray(slot_pix)].reshape(nblk, tpb * p, 3)
    cb = tuple(c[jnp.asarray(slot_tile)].reshape(nblk, tpb, -1) for c in cands)

    def keys(x):
        return _nearest_key(scene, gpos, gmat, cam_pos, _rot(cam_mat, x[0]), x[1])

    def shade(x):
        return _render_block(cam_pos, cam_mat, scene, gpos, gmat, lpos, ldir, x[0], with_rgb, x[1])

    def lmap(f, xs):  # lax.map over the blocks, or one call when there is one block
        if nblk > 1:
            return jax.lax.map(f, xs)
        return jax.tree.map(lambda y: y[None], f(jax.tree.map(lambda y: y[0], xs)))

    best = lmap(keys, (dirs, cb)).reshape(ns, p)
    if spill.shape[0]:  # the crowded tiles, cast against every geom: exact there
        v = spill.shape[0]
        sd = cam.dirs[jnp.asarray(tile_pix)[spill]]  # (V, P, 3)
        vb = max(1, min(tpb, v))
        nvb = -(-v // vb)
        sd = jnp.concatenate([sd, jnp.broadcast_to(sd[:1], (nvb * vb - v,) + sd.shape[1:])])
        dense = lambda d: _nearest_key(scene, gpos, gmat, cam_pos, _rot(cam_mat, d))
        sk = (
            dense(sd.reshape(-1, 3)) if nvb == 1 else jax.lax.map(dense, sd.reshape(nvb, vb * p, 3))
        )
        best = best.at[spill].min(sk.reshape(-1, p)[:v])
    out = lmap(shade, (dirs, best.reshape(nblk, tpb * p)))
    hw = (cam.height, cam.width)
    out = [x.reshape((ns * p,) + x.shape[2:])[jnp.asarray(inv)] for x in out]
    return [x.reshape(hw + x.shape[1:]) for x in out]


def _run_culled(cam: Camera, scene: Scene, data, block_size, with_rgb):
    """``_run`` with tile culling when ``scene.cull_tile`` (dense otherwise): a ``lax.cond``
    between the culled and the dense caster on the overflow flag. Under ``vmap`` that cond
    becomes a select that runs both; ``render_batch`` places it outside its vmap instead."""
    if not scene.cull_tile:
        return _run(cam, scene, data, block_size, with_rgb)
    cull = _cull(cam, scene, data)
    return jax.lax.cond(
        cull[2],
        lambda: _run(cam, scene, data, block_size, with_rgb),
        lambda: _run(cam, scene, data, block_size, with_rgb, cull),
    )


def render(
    cam: Camera, scene: Scene, data, block_size: int | None = 4096, with_depth: bool = False
):
    """RGB uint8 (H, W, 3) and geom-id segmentation int32 (H, W), -1 = background.

    ``data`` is an ``mjx.Data`` (or anything with geom_xpos, geom_xmat, cam_xpos, cam_xmat, xpos,
    xmat after kinematics). Pure and jit/vmap-able: ``jax.vmap(lambda d: render(cam, scene, d))``.
    ``block_size`` rays are cast at a time (``lax.map`` over blocks) to bound memory.
    With ``with_depth`` also returns the float32 distance along each pixel's unit ray (the value
    ``mj_ray`` returns, -1 = background).
    """
    seg, depth, rgb = _run_culled(cam, scene, data, block_size, True)
    rgb = _to_uint8(rgb)
    return (rgb, seg, depth) if with_depth else (rgb, seg)


def _to_uint8(rgb):
    return jnp.round(rgb * 255.0).astype(jnp.uint8)


def render_seg(cam: Camera, scene: Scene, data, block_size: int | None = 4096):
    """Geom-id segmentation (H, W) int32 and ray distance (H, W) float32 without shading."""
    seg, depth = _run_culled(cam, scene, data, block_size, False)
    return seg, depth


def render_batch(
    cam: Camera,
    scene: Scene,
    data,
    block_size: int | None = 4096,
    worlds_per_call: int | None = 32,
    seg_only: bool = False,
):
    """``jax.vmap(render)`` over a leading world axis, in ``lax.map`` steps of ``worlds_per_call``
    worlds (the batch is padded with copies of world 0 and the padding dropped).

    Why: on an H100 the XLA compile of the vmapped caster grew with the batch (256x256 RGB:
    2.9 s at 8 worlds, 6.1 s at 32, 35.5 s at 64, not done in 110 s at 256), while frames/s
    was already 24k at 64 worlds (docs/BENCHMARKS.md). Mapping over fixed-size world chunks keeps
    the compiled body that of ``worlds_per_call`` worlds for any batch. The default is 32, the
    largest measured body that compiled fast (6.1 s, 18.5k frames/s); 64-world chunks at 1,024
    worlds did not compile within 75 s. ``None``/0 = plain vmap.
    With ``scene.cull_tile`` each call culls its worlds' tiles first and one ``lax.cond`` per
    call (a real branch: it is outside the vmap) casts them all culled, or all densely if one
    of its worlds has more than ``cull_spill`` crowded tiles (see ``_cull``).
    Returns (rgb (N, H, W, 3) uint8, seg (N, H, W) int32); with ``seg_only`` (no shading)
    (seg, depth (N, H, W) float32) as ``render_seg``.
    """

    def cast(p, cull):
        out = jax.vmap(lambda d, c: _run(cam, scene, d, block_size, not seg_only, c))(p, cull)
        return (out[0], out[1]) if seg_only else (_to_uint8(out[2]), out[0])

    def one(p):
        if not scene.cull_tile:
            return cast(p, None)
        cull = jax.vmap(lambda d: _cull(cam, scene, d))(p)
        return jax.lax.cond(jnp.any(cull[2]), lambda: cast(p, None), lambda: cast(p, cull))

    poses = Poses(
        geom_xpos=data.geom_xpos,
        geom_xmat=data.geom_xmat,
        cam_xpos=data.cam_xpos,
        cam_xmat=data.cam_xmat,
        xpos=data.xpos,
        xmat=data.xmat,
    )  # only what the camera reads
    return map_worlds(one, poses, worlds_per_call)


def map_worlds(fn, xs, worlds: int | None):
    """``fn(xs)`` for a batch pytree ``xs`` (leading axis = world; None leaves allowed) in
    ``lax.map`` steps of ``worlds`` worlds: strided chunks (chunk j = worlds j, j + nc, ...), so
    the world axis stays the minor one and a world-sharded batch keeps its sharding inside each
    step; a batch that is not a multiple is padded with copies of world 0 and the padding
    dropped. ``worlds`` None/0 or >= the batch: one call, the same program as without chunking.
    The camera (``render_batch``) and the evaluator's model step use it."""
    n = jax.tree.leaves(xs)[0].shape[0]
    w = int(worlds or 0)
    if not w or n <= w:
        return fn(xs)
    nc = -(-n // w)

    def chunked(x):
        if nc * w != n:
            x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (nc * w - n,) + x.shape[1:])])
        return jnp.swapaxes(x.reshape((w, nc) + x.shape[1:]), 0, 1)

    def unchunked(y):
        return jnp.swapaxes(y, 0, 1).reshape((nc * w,) + y.shape[2:])[:n]

    return jax.tree.map(unchunked, jax.lax.map(fn, jax.tree.map(chunked, xs)))
