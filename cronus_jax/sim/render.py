"""A pure-JAX ray caster for MuJoCo / MJX scenes.

One camera ray goes through each pixel centre. It is tested analytically against every rendered
primitive geom (plane, sphere, capsule, ellipsoid, cylinder, box), and the closest hit is shaded:
ambient light plus Lambertian diffuse light, with optional hard shadows and procedural checker
textures. Everything after the host-side :class:`RenderSpec` is plain ``jax.numpy``. It has no
OpenGL and no Warp, runs unchanged on CPU/GPU/TPU, can be jitted, and maps over a batch of MJX
``Data`` with ``jax.vmap``::

    spec = RenderSpec.from_model(mj_model, camera="front", height=224, width=224)
    out = jax.jit(jax.vmap(functools.partial(render, spec)))(batched_mjx_data)
    out["rgb"]           # uint8   (B, H, W, 3)
    out["depth"]         # float32 (B, H, W), metres along the camera's -z axis
    out["segmentation"]  # int32   (B, H, W), MuJoCo geom id, -1 for background

Conventions (these follow MuJoCo's own renderer and ``mj_ray``; see ``tests/test_render.py``):

* Camera: it looks along -z of ``cam_xmat``, with +y up and +x right in the image. ``cam_fovy`` is
  the vertical field of view in degrees, the horizontal extent follows from the aspect ratio W/H,
  and rays go through pixel centres. Row 0 is the top of the image. Depth is the distance along the
  camera's -z axis, as in MuJoCo's depth buffer; pixels that miss everything, or whose hit lies
  outside ``[znear, zfar]`` (``model.vis.map.znear/zfar * model.stat.extent``), are background.
  Their depth is ``zfar`` by default, as in ``mujoco.Renderer``.
* Planes are one-sided, as in MuJoCo: they can only be seen from their +z side. A plane with
  ``size[0] > 0`` is bounded to ``|x| <= size[0]`` (likewise y); a size of 0 means unbounded.
* Colour: the geom's ``rgba``, or its material's ``rgba`` when the geom keeps the default
  ``rgba`` (0.5 0.5 0.5 1). Geoms with alpha 0 are skipped. By default geom groups 0-2 are
  rendered, as in ``mjvOption``.
* Textures: a material with a two-colour 2D texture (e.g. ``builtin="checker"``) becomes a
  procedural :class:`Checker`, multiplied by the material's rgba; other 2D textures give their
  mean colour. On planes this reproduces MuJoCo's mapping (measured against ``mujoco.Renderer``):
  a checker cell is ``1/texrepeat`` metres with ``texuniform="true"`` (one texture image spans
  2/texrepeat metres) or an infinite plane, ``size/texrepeat`` otherwise, and cells are counted
  from the plane's (-x, -y) corner (from its origin when infinite). On other geoms a 3D checker
  of ``1/texrepeat`` cells stands in for MuJoCo's per-primitive mapping. A material whose name
  starts with ``checker`` and has no texture gets a checker of its colour and half its colour.
  ``textures={geom or material name: Checker(...) or None}`` overrides all of these.
* Lights: directional, point and spot lights, plus the headlight (a directional light along the
  camera's view) when ``model.vis.headlight.active`` is on, with the lights' diffuse colours.
  Ambient light is the sum of the lights' and the headlight's ambient colours. Lights are static:
  MJX ``Data`` carries no light poses, so their poses come from ``mj_forward`` on the host when
  the spec is built. Specular and reflection terms are not modelled.

Cost: the primary pass folds over the geoms, ``RenderSpec.geom_chunk`` at a time, into a running
per-pixel minimum, so memory is O(H * W) per image for any number of geoms and the work is
H * W * n_geoms small analytic tests. The winning geom is shaded once per pixel. Shadows add one
any-hit pass per shadow-casting light.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = [
    "Checker",
    "Light",
    "RenderSpec",
    "render",
    "render_batch",
    "ray_geom",
    "PLANE",
    "SPHERE",
    "CAPSULE",
    "ELLIPSOID",
    "CYLINDER",
    "BOX",
]

# mjtGeom values.
PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX = 0, 2, 3, 4, 5, 6
SUPPORTED_TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)
_TYPE_NAMES = {0: "plane", 1: "hfield", 2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box", 7: "mesh", 8: "sdf"}
_DEFAULT_GEOM_RGBA = (0.5, 0.5, 0.5, 1.0)
_INF = float("inf")

Vec = tuple  # a 3-tuple of broadcastable arrays (x, y, z)


# ----------------------------------------------------------------------------------------------
# Static description of what is rendered.


def _f3(v) -> tuple[float, float, float]:
    a = np.broadcast_to(np.asarray(v, dtype=np.float64).reshape(-1), (3,))
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclasses.dataclass(frozen=True)
class Checker:
    """A procedural checker texture, evaluated at the hit point in the geom's local frame.

    Cell ``(i, j[, k]) = floor((q - origin) / cell)``. Cells whose index sum is odd get ``rgb1`` and
    even ones get ``rgb2``. Planes use (x, y) only; other geoms use all three axes. ``cell`` is a
    length in metres or a per-axis 3-tuple.
    """

    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float]
    cell: float | tuple[float, float, float] = 0.1
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        object.__setattr__(self, "rgb1", _f3(self.rgb1))
        object.__setattr__(self, "rgb2", _f3(self.rgb2))
        object.__setattr__(self, "cell", _f3(self.cell))
        object.__setattr__(self, "origin", _f3(self.origin))
        if min(self.cell) <= 0:
            raise ValueError(f"Checker cell sizes must be positive, got {self.cell}.")


@dataclasses.dataclass(frozen=True)
class Light:
    """One light. ``kind`` is 'directional', 'point', 'spot' or 'headlight'.

    ``direction`` is the world direction the light shines along (directional, spot). The headlight
    shines along the camera's -z axis and ignores ``direction``/``position``. ``cutoff`` (degrees)
    and ``exponent`` shape a spot cone as in OpenGL, and ``attenuation`` is (constant, linear,
    quadratic) for point and spot lights.
    """

    kind: str = "directional"
    diffuse: tuple[float, float, float] = (0.7, 0.7, 0.7)
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cutoff: float = 180.0
    exponent: float = 0.0
    attenuation: tuple[float, float, float] = (1.0, 0.0, 0.0)
    castshadow: bool = True

    def __post_init__(self):
        if self.kind not in ("directional", "point", "spot", "headlight"):
            raise ValueError(f"Unknown light kind {self.kind!r}; use 'directional', 'point', 'spot' or 'headlight'.")
        object.__setattr__(self, "diffuse", _f3(self.diffuse))
        d = np.asarray(_f3(self.direction))
        n = np.linalg.norm(d)
        if self.kind in ("directional", "spot") and n == 0:
            raise ValueError("A directional or spot light needs a non-zero direction.")
        object.__setattr__(self, "direction", _f3(d / n if n > 0 else d))
        object.__setattr__(self, "position", _f3(self.position))
        object.__setattr__(self, "attenuation", _f3(self.attenuation))
        object.__setattr__(self, "cutoff", float(self.cutoff))
        object.__setattr__(self, "exponent", float(self.exponent))
        object.__setattr__(self, "castshadow", bool(self.castshadow))


def _name(model, objtype: int, i: int) -> str:
    import mujoco

    return mujoco.mj_id2name(model, objtype, i) or ""


def _texture_checker(model, mat: int, geom_type: int, geom_size: np.ndarray) -> Checker | tuple | None:
    """The material's 2D RGB texture as a Checker (two colours) or a flat mean colour (otherwise)."""
    import mujoco

    texid = np.asarray(model.mat_texid).reshape(model.nmat, -1)[mat]
    tex = -1
    for role in (int(mujoco.mjtTextureRole.mjTEXROLE_RGB), int(mujoco.mjtTextureRole.mjTEXROLE_RGBA)):
        if role < texid.shape[0] and texid[role] >= 0:
            tex = int(texid[role])
            break
    if tex < 0 or int(model.tex_type[tex]) != int(mujoco.mjtTexture.mjTEXTURE_2D):
        return None
    w, h, c = int(model.tex_width[tex]), int(model.tex_height[tex]), int(model.tex_nchannel[tex])
    adr = int(model.tex_adr[tex])
    img = np.asarray(model.tex_data[adr : adr + w * h * c], dtype=np.float64).reshape(h, w, c)[..., :3] / 255.0
    mat_rgb = np.asarray(model.mat_rgba[mat][:3], dtype=np.float64)
    colours = np.unique(img.reshape(-1, 3), axis=0)
    if len(colours) > 2:
        return tuple(img.reshape(-1, 3).mean(0) * mat_rgb)  # not a checker: flat mean colour
    # Image row 0 is the top (v = 1) of the texture, so world cell (0, 0) is the bottom-left
    # quadrant of the image; cell (1, 0) is the bottom-right one.
    even = img[(3 * h) // 4, w // 4] * mat_rgb
    odd = img[(3 * h) // 4, (3 * w) // 4] * mat_rgb
    rep = np.asarray(model.mat_texrepeat[mat], dtype=np.float64)
    rep = np.where(rep > 0, rep, 1.0)
    uniform = bool(model.mat_texuniform[mat])
    if geom_type == PLANE:
        sx, sy = float(geom_size[0]), float(geom_size[1])
        finite = sx > 0 and sy > 0
        if uniform or not finite:
            cell = (1.0 / rep[0], 1.0 / rep[1], 1.0)
        else:
            cell = (sx / rep[0], sy / rep[1], 1.0)
        origin = (-sx, -sy, 0.0) if finite else (0.0, 0.0, 0.0)
        return Checker(tuple(odd), tuple(even), cell, origin)
    # Non-plane geoms: MuJoCo's per-primitive texture mapping is not reproduced; a 3D checker
    # with cells of 1/texrepeat metres stands in for it.
    return Checker(tuple(odd), tuple(even), (1.0 / rep[0], 1.0 / rep[1], 1.0 / rep[0]))


@dataclasses.dataclass(frozen=True)
class RenderSpec:
    """Everything static about a rendered view. Build it with :meth:`RenderSpec.from_model`.

    It is frozen and hashable: it can be closed over (``functools.partial(render, spec)``) or passed
    as a static argument to ``jax.jit``. Geom indices in ``geom_ids`` are MuJoCo geom ids.
    """

    height: int
    width: int
    camera_id: int
    camera_name: str
    fovy: float
    znear: float
    zfar: float
    geom_ids: tuple[int, ...]
    geom_types: tuple[int, ...]
    geom_sizes: tuple[tuple[float, float, float], ...]
    geom_rgb: tuple[tuple[float, float, float], ...]
    geom_emission: tuple[float, ...]
    geom_textures: tuple[Checker | None, ...]
    lights: tuple[Light, ...]
    ambient: tuple[float, float, float]
    shadows: bool = False
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    background_depth: float = 0.0
    geom_chunk: int = 4

    @classmethod
    def from_model(
        cls,
        model,
        camera: int | str = 0,
        height: int = 224,
        width: int = 224,
        *,
        geom_groups: Sequence[int] = (0, 1, 2),
        textures: Mapping[str, Checker | None] | None = None,
        lights: Sequence[Light] | None = None,
        ambient: float | Sequence[float] | None = None,
        diffuse: float | Sequence[float] | None = None,
        headlight: bool | None = None,
        shadows: bool = False,
        background: Sequence[float] = (0.0, 0.0, 0.0),
        background_depth: float | None = None,
        data=None,
        unsupported: str = "warn",
        geom_chunk: int = 4,
    ) -> "RenderSpec":
        """Builds the spec on the host from a ``mujoco.MjModel``.

        Args:
          model: the ``mujoco.MjModel`` (not an ``mjx.Model``: names, materials and textures are read).
          camera: camera name or id.
          height, width: image size in pixels.
          geom_groups: geom groups to render (MuJoCo's default visible groups are 0, 1, 2).
          textures: per geom name or material name, a :class:`Checker` or ``None`` (no texture),
            overriding what the model's materials give.
          lights: explicit lights; by default the model's active lights plus the headlight, or one
            top light (directional, straight down) if the model gives none.
          ambient: ambient colour (scalar or rgb); by default the sum of the model lights' and the
            headlight's ambient colours (0.3 with the fallback top light, 0.2 with explicit lights).
          diffuse: overrides every light's diffuse colour (scalar or rgb).
          headlight: force the headlight on/off; by default ``model.vis.headlight.active != 0``.
          shadows: cast one shadow ray per light per pixel (hard shadows; the headlight casts none).
          background: rgb in [0, 1] for pixels that hit nothing.
          background_depth: depth for pixels that hit nothing; by default ``zfar``, as MuJoCo.
          data: an ``mujoco.MjData`` after ``mj_forward`` to read light poses from; by default the
            model's ``qpos0`` pose.
          unsupported: what to do with rendered geoms of unsupported type (mesh, hfield, sdf):
            'warn' (skip with a warning), 'raise' or 'ignore' (skip silently).
          geom_chunk: geoms tested per step of the primary pass (memory is O(H * W * geom_chunk)
            per image; more geoms of one type run as a lax.scan over chunks).
        """
        import mujoco

        height, width = int(height), int(width)
        if height <= 0 or width <= 0:
            raise ValueError(f"Image size must be positive, got {height}x{width}.")
        cam_names = [_name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        if isinstance(camera, str):
            if camera not in cam_names:
                listed = ", ".join(repr(n) if n else f"#{i} (unnamed)" for i, n in enumerate(cam_names)) or "none"
                raise ValueError(f"Camera {camera!r} is not in the model; the cameras that exist are: {listed}.")
            cam_id = cam_names.index(camera)
        else:
            cam_id = int(camera)
            if not 0 <= cam_id < model.ncam:
                raise ValueError(f"Camera id {cam_id} is out of range; the model has {model.ncam} camera(s).")
        proj = getattr(model, "cam_projection", None)
        if proj is not None and int(np.asarray(proj)[cam_id]) != 0:
            raise ValueError(f"Camera {cam_names[cam_id] or cam_id!r} is orthographic; only perspective cameras are supported.")
        if np.any(np.asarray(model.cam_sensorsize[cam_id]) > 0):
            raise ValueError(
                f"Camera {cam_names[cam_id] or cam_id!r} uses sensorsize/focal intrinsics; only fovy cameras are supported."
            )
        if unsupported not in ("warn", "raise", "ignore"):
            raise ValueError(f"unsupported must be 'warn', 'raise' or 'ignore', got {unsupported!r}.")

        textures = dict(textures or {})
        groups = set(int(g) for g in geom_groups)
        ids, types, sizes, rgbs, emis, texs, skipped = [], [], [], [], [], [], []
        for g in range(model.ngeom):
            if int(model.geom_group[g]) not in groups:
                continue
            gtype = int(model.geom_type[g])
            mat = int(model.geom_matid[g])
            rgba = np.asarray(model.geom_rgba[g], dtype=np.float64)
            if mat >= 0 and np.allclose(rgba, _DEFAULT_GEOM_RGBA):
                rgba = np.asarray(model.mat_rgba[mat], dtype=np.float64)
            if rgba[3] <= 0:
                continue
            gname = _name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
            if gtype not in SUPPORTED_TYPES:
                skipped.append(f"{gname or '#' + str(g)} ({_TYPE_NAMES.get(gtype, gtype)})")
                continue
            size = np.asarray(model.geom_size[g], dtype=np.float64)
            mname = _name(model, mujoco.mjtObj.mjOBJ_MATERIAL, mat) if mat >= 0 else ""
            rgb = rgba[:3]
            tex = None
            if gname and gname in textures:
                tex = textures[gname]
            elif mname and mname in textures:
                tex = textures[mname]
            elif mat >= 0:
                t = _texture_checker(model, mat, gtype, size)
                if isinstance(t, tuple):
                    rgb = np.asarray(t)
                elif t is not None:
                    tex = t
                elif mname.lower().startswith("checker"):
                    rep = np.asarray(model.mat_texrepeat[mat], dtype=np.float64)
                    rep = np.where(rep > 0, rep, 1.0)
                    tex = Checker(tuple(rgb), tuple(0.5 * rgb), (1.0 / rep[0], 1.0 / rep[1], 1.0 / rep[0]))
            if tex is not None and not isinstance(tex, Checker):
                raise TypeError(f"Texture for geom {gname or g!r} must be a Checker or None, got {type(tex).__name__}.")
            ids.append(g)
            types.append(gtype)
            sizes.append(_f3(size))
            rgbs.append(_f3(rgb))
            emis.append(float(model.mat_emission[mat]) if mat >= 0 else 0.0)
            texs.append(tex)
        if skipped and unsupported != "ignore":
            msg = f"Geoms of unsupported type are not rendered: {', '.join(skipped)}."
            if unsupported == "raise":
                raise ValueError(msg)
            warnings.warn(msg, stacklevel=2)

        # Lights.
        hl = model.vis.headlight
        use_headlight = bool(hl.active) if headlight is None else bool(headlight)
        if lights is None:
            lights_out, amb = [], np.zeros(3)
            if model.nlight:
                if data is None:
                    data = mujoco.MjData(model)
                    mujoco.mj_forward(model, data)
                ltype = getattr(model, "light_type", None)
                for i in range(model.nlight):
                    if not bool(model.light_active[i]):
                        continue
                    if ltype is not None:
                        kind = {0: "spot", 1: "directional", 2: "point"}.get(int(ltype[i]), "point")
                    else:  # MuJoCo < 3.3: light_directional
                        kind = "directional" if bool(model.light_directional[i]) else "spot"
                    lights_out.append(
                        Light(
                            kind=kind,
                            diffuse=tuple(model.light_diffuse[i]),
                            direction=tuple(data.light_xdir[i]),
                            position=tuple(data.light_xpos[i]),
                            cutoff=float(model.light_cutoff[i]) if kind == "spot" else 180.0,
                            exponent=float(model.light_exponent[i]) if kind == "spot" else 0.0,
                            attenuation=tuple(model.light_attenuation[i]),
                            castshadow=bool(model.light_castshadow[i]),
                        )
                    )
                    amb = amb + np.asarray(model.light_ambient[i], dtype=np.float64)
            if use_headlight:
                lights_out.append(Light(kind="headlight", diffuse=tuple(hl.diffuse), castshadow=False))
                amb = amb + np.asarray(hl.ambient, dtype=np.float64)
            if not lights_out:
                lights_out = [Light(kind="directional", diffuse=(0.7, 0.7, 0.7), direction=(0.0, 0.0, -1.0))]
                amb = np.full(3, 0.3)
        else:
            lights_out = list(lights)
            if use_headlight and headlight is not None and not any(l.kind == "headlight" for l in lights_out):
                lights_out.append(Light(kind="headlight", diffuse=tuple(hl.diffuse), castshadow=False))
            amb = np.full(3, 0.2)
        if ambient is not None:
            amb = np.broadcast_to(np.asarray(ambient, dtype=np.float64).reshape(-1), (3,))
        if diffuse is not None:
            lights_out = [dataclasses.replace(l, diffuse=_f3(diffuse)) for l in lights_out]

        extent = float(model.stat.extent)
        znear = float(model.vis.map.znear) * extent
        zfar = float(model.vis.map.zfar) * extent
        return cls(
            height=height,
            width=width,
            camera_id=cam_id,
            camera_name=cam_names[cam_id],
            fovy=float(model.cam_fovy[cam_id]),
            znear=znear,
            zfar=zfar,
            geom_ids=tuple(ids),
            geom_types=tuple(types),
            geom_sizes=tuple(sizes),
            geom_rgb=tuple(rgbs),
            geom_emission=tuple(emis),
            geom_textures=tuple(texs),
            lights=tuple(lights_out),
            ambient=_f3(amb),
            shadows=bool(shadows),
            background=_f3(background),
            background_depth=float(zfar if background_depth is None else background_depth),
            geom_chunk=int(geom_chunk),
        )


# ----------------------------------------------------------------------------------------------
# Ray / primitive intersection in the geom's local frame. Points and directions are 3-tuples of
# broadcastable arrays; sizes are 3-tuples too. Each returns the ray parameter t of the first
# crossing of the surface with t >= tmin (the ray is p + t * v, v need not be unit), or inf.


def _first(tmin, *cands):
    out = jnp.inf
    for t, ok in cands:
        out = jnp.where(ok & (t >= tmin) & (t < out), t, out)
    return out


def _ball_roots(p, v, r2):
    """Both ray parameters where |p + t v| = sqrt(r2) (p, v: tuples of 2 or 3 components).

    Ascending, inf where the ray misses. The discriminant is taken from the ray's closest approach
    to the centre, a * (r^2 - |p - (p.v / v.v) v|^2), rather than b^2 - a c: this keeps float32
    accurate for rays that graze the surface (silhouettes), where b^2 and a c nearly cancel.
    """
    a = sum(vk * vk for vk in v)
    b = sum(pk * vk for pk, vk in zip(p, v))
    c = sum(pk * pk for pk in p) - r2
    a_ok = a > 0
    a_safe = jnp.where(a_ok, a, 1.0)
    s = b / a_safe
    l2 = sum((pk - s * vk) * (pk - s * vk) for pk, vk in zip(p, v))
    disc = a * (r2 - l2)
    ok = (disc >= 0) & a_ok
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    q = -(b + jnp.copysign(sq, b))  # no cancellation: |q| = |b| + sqrt(disc)
    r1 = q / a_safe
    r2_ = jnp.where(q != 0, c / jnp.where(q != 0, q, 1.0), r1)
    t0, t1 = jnp.minimum(r1, r2_), jnp.maximum(r1, r2_)
    return jnp.where(ok, t0, jnp.inf), jnp.where(ok, t1, jnp.inf), ok


def _dot(a: Vec, b: Vec):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _hit_plane(size, p, v, tmin=0.0):
    t = -p[2] / jnp.where(v[2] < 0, v[2], -1.0)
    ok = v[2] < 0  # front face only, as MuJoCo
    for k in (0, 1):
        s = size[k]
        ok = ok & ((s <= 0) | (jnp.abs(p[k] + t * v[k]) <= s))
    return _first(tmin, (t, ok))


def _hit_sphere(size, p, v, tmin=0.0):
    r = size[0]
    t0, t1, ok = _ball_roots(p, v, r * r)
    return _first(tmin, (t0, ok), (t1, ok))


def _hit_ellipsoid(size, p, v, tmin=0.0):
    ps = tuple(p[k] / size[k] for k in range(3))
    vs = tuple(v[k] / size[k] for k in range(3))
    t0, t1, ok = _ball_roots(ps, vs, 1.0)
    return _first(tmin, (t0, ok), (t1, ok))


def _side(r, h, p, v):
    """Both crossings of the infinite cylinder x^2 + y^2 = r^2 that lie within |z| <= h."""
    t0, t1, ok = _ball_roots(p[:2], v[:2], r * r)
    return [(t, ok & (jnp.abs(p[2] + t * v[2]) <= h)) for t in (t0, t1)]


def _hit_capsule(size, p, v, tmin=0.0):
    r, h = size[0], size[1]
    cands = _side(r, h, p, v)
    for s in (1.0, -1.0):
        pz = p[2] - s * h
        t0, t1, ok = _ball_roots((p[0], p[1], pz), v, r * r)
        for t in (t0, t1):  # only the outer hemisphere of each end cap
            cands.append((t, ok & (s * (pz + t * v[2]) >= 0)))
    return _first(tmin, *cands)


def _hit_cylinder(size, p, v, tmin=0.0):
    r, h = size[0], size[1]
    cands = _side(r, h, p, v)
    nz = v[2] != 0
    vz = jnp.where(nz, v[2], 1.0)
    for s in (1.0, -1.0):
        t = (s * h - p[2]) / vz
        x, y = p[0] + t * v[0], p[1] + t * v[1]
        cands.append((t, nz & (x * x + y * y <= r * r)))
    return _first(tmin, *cands)


def _hit_box(size, p, v, tmin=0.0):
    lo, hi = -jnp.inf, jnp.inf
    for k in range(3):
        s, pk, vk = size[k], p[k], v[k]
        nz = vk != 0
        inv = 1.0 / jnp.where(nz, vk, 1.0)
        ta, tb = (-s - pk) * inv, (s - pk) * inv
        inside = jnp.abs(pk) <= s
        lo = jnp.maximum(lo, jnp.where(nz, jnp.minimum(ta, tb), jnp.where(inside, -jnp.inf, jnp.inf)))
        hi = jnp.minimum(hi, jnp.where(nz, jnp.maximum(ta, tb), jnp.where(inside, jnp.inf, -jnp.inf)))
    ok = lo <= hi
    return _first(tmin, (lo, ok), (hi, ok))


_HIT = {PLANE: _hit_plane, SPHERE: _hit_sphere, CAPSULE: _hit_capsule, ELLIPSOID: _hit_ellipsoid, CYLINDER: _hit_cylinder, BOX: _hit_box}


def _normals_local(gtype, size, q):
    """Outward surface normal (unnormalised, local frame) at a surface point q, per geom type."""
    x, y, z = q
    zero, one = jnp.zeros_like(x), jnp.ones_like(x)
    sx, sy, sz = size
    cap = jnp.abs(jnp.abs(z) - sy) < jnp.abs(jnp.sqrt(x * x + y * y) - sx)  # cylinder: on a cap?
    sgn_z = jnp.where(z >= 0, one, -one)
    bx, by, bz = jnp.abs(x) / sx, jnp.abs(y) / sy, jnp.abs(z) / sz
    bxm = (bx >= by) & (bx >= bz)
    bym = ~bxm & (by >= bz)
    bzm = ~bxm & ~bym
    table = {
        PLANE: (zero, zero, one),
        SPHERE: (x, y, z),
        ELLIPSOID: (x / (sx * sx), y / (sy * sy), z / (sz * sz)),
        CAPSULE: (x, y, z - jnp.clip(z, -sy, sy)),
        CYLINDER: (jnp.where(cap, zero, x), jnp.where(cap, zero, y), jnp.where(cap, sgn_z, zero)),
        BOX: (
            jnp.where(bxm, jnp.sign(x), zero),
            jnp.where(bym, jnp.sign(y), zero),
            jnp.where(bzm, jnp.sign(z), zero),
        ),
    }
    if isinstance(gtype, int):
        return table[gtype]
    out = (zero, zero, one)
    for t, n in table.items():
        sel = gtype == t
        out = tuple(jnp.where(sel, n[k], out[k]) for k in range(3))
    return out


def _normalize(v: Vec) -> Vec:
    n = jnp.sqrt(_dot(v, v))
    n = jnp.where(n > 0, n, 1.0)
    return tuple(c / n for c in v)


def ray_geom(geom_type: int, size, pos, mat, pnt, vec):
    """Intersects rays with one geom in world coordinates (like ``mujoco.mju_rayGeom``).

    Args:
      geom_type: an mjtGeom value (static Python int).
      size: (3,) geom size; pos: (3,) geom position; mat: (3, 3) or (9,) geom rotation matrix.
      pnt, vec: (..., 3) ray origins and directions (``vec`` need not be unit length).

    Returns:
      (dist, normal): dist (...,) is the x of the first hit ``pnt + x * vec`` with ``x >= 0``, or inf;
      normal (..., 3) is the unit outward world normal there (meaningless on a miss).
    """
    size = jnp.asarray(size)
    mat = jnp.reshape(jnp.asarray(mat), (3, 3))
    pos = jnp.asarray(pos)
    pnt, vec = jnp.asarray(pnt), jnp.asarray(vec)
    d = pnt - pos
    p = tuple(_dot((d[..., 0], d[..., 1], d[..., 2]), (mat[0, k], mat[1, k], mat[2, k])) for k in range(3))
    v = tuple(_dot((vec[..., 0], vec[..., 1], vec[..., 2]), (mat[0, k], mat[1, k], mat[2, k])) for k in range(3))
    sz = (size[0], size[1], size[2])
    t = _HIT[int(geom_type)](sz, p, v)
    tt = jnp.where(jnp.isfinite(t), t, 0.0)
    q = tuple(p[k] + tt * v[k] for k in range(3))
    nl = _normalize(_normals_local(int(geom_type), sz, q))
    nw = jnp.stack([_dot((mat[i, 0], mat[i, 1], mat[i, 2]), nl) for i in range(3)], axis=-1)
    return t, nw


# ----------------------------------------------------------------------------------------------
# Rendering.


def _fold_geoms(spec: RenderSpec, per_geom, init, body):
    """Per geom type, folds ``carry = body(carry, gtype, params_j)`` from ``init`` over its geoms.

    Returns one final carry per geom type present. ``per_geom`` is a tuple of arrays with the
    rendered geoms on the leading axis; ``params_j`` is geom j's slice of them followed by its
    rendered-geom index, its size (3,) and ``valid`` (False for the padding of a last partial
    chunk). ``spec.geom_chunk`` geoms are unrolled per step into one element-wise (fused,
    vectorised) update of the (H, W) carry; a type with more geoms runs as a ``lax.scan`` over such
    chunks, so memory stays O(H * W) per image for any number of geoms.
    """
    chunk = max(1, int(spec.geom_chunk))
    types = np.asarray(spec.geom_types, dtype=np.int32)
    sizes = np.asarray(spec.geom_sizes, dtype=np.float32)
    results = []
    for gtype in SUPPORTED_TYPES:
        idx = np.nonzero(types == gtype)[0].astype(np.int32)
        n = len(idx)
        if n == 0:
            continue
        n_pad = -(-n // chunk) * chunk if n > chunk else n
        pad = np.concatenate([idx, np.full(n_pad - n, idx[-1], np.int32)])
        params = tuple(a[pad] for a in per_geom) + (
            jnp.asarray(pad),
            jnp.asarray(sizes[pad]),
            jnp.asarray(np.arange(n_pad) < n),
        )

        def step(c, prm, gtype=gtype):
            for j in range(prm[0].shape[0]):
                c = body(c, gtype, tuple(a[j] for a in prm))
            return c, None

        if n_pad <= chunk:
            out, _ = step(init, params)
        else:
            params = jax.tree.map(lambda a: a.reshape((n_pad // chunk, chunk) + a.shape[1:]), params)
            out, _ = lax.scan(step, init, params)
        results.append(out)
    return results


def _primary(spec: RenderSpec, o_l, B, x, y):
    """Closest hit (t, rendered-geom index) per pixel over all geoms, for camera rays (x, y, -1)."""
    H, W = y.shape[0], x.shape[0]

    def body(carry, gtype, prm):
        ol, Bj, gi, sz, valid = prm  # (3,), (3, 3), (), (3,), ()
        bt, bg = carry
        v = tuple(Bj[k, 0] * x[None, :] + Bj[k, 1] * y[:, None] - Bj[k, 2] for k in range(3))
        t = _HIT[gtype]((sz[0], sz[1], sz[2]), (ol[0], ol[1], ol[2]), v, spec.znear)  # (H, W)
        take = valid & ((t < bt) | ((t == bt) & (gi < bg)))  # ties: the lower index
        return jnp.where(take, t, bt), jnp.where(take, gi, bg)

    init = (jnp.full((H, W), jnp.inf, jnp.float32), jnp.zeros((H, W), jnp.int32))
    per_type = _fold_geoms(spec, (o_l, B), init, body)
    # The per-type minima are combined by one variadic reduce (measured faster on CPU than chaining
    # the types through one carry, or merging them with selects).
    ts = jnp.stack([r[0] for r in per_type], axis=-1)
    gs = jnp.stack([r[1] for r in per_type], axis=-1)

    def comp(a, b):
        take_a = (a[0] < b[0]) | ((a[0] == b[0]) & (a[1] < b[1]))
        return jnp.where(take_a, a[0], b[0]), jnp.where(take_a, a[1], b[1])

    t, g = lax.reduce((ts, gs), (jnp.array(jnp.inf, ts.dtype), jnp.array(0, jnp.int32)), comp, (ts.ndim - 1,))
    return _materialize_hit(t, g)


# Platforms whose XLA fuses too eagerly without a buffer after the primary pass (see below).
_DOT_BARRIER_PLATFORMS = ("cpu",)


def _materialize_hit(t, g):
    """Returns (t, g) unchanged; on CPU they are routed through an identity matmul.

    XLA:CPU drops optimization barriers before fusing and re-evaluates cheap element-wise chains
    inside every consumer. Without a buffer here, the closest-hit selection (all the intersection
    tests but their square roots and divisions) is recomputed in each shading fusion and for each
    of the ~40 gathered geom parameters: 20-60x slower. A dot is never fused on CPU, so its input
    and output are real buffers. The identity product at HIGHEST precision is exact (t is made
    finite first; g < 2^24 is exact in float32).
    """
    big = jnp.float32(3e38)

    def via_dot(t, g):
        x = jnp.stack([jnp.where(t < big, t, big), g.astype(jnp.float32)], axis=-1)
        y = jnp.einsum("...k,kj->...j", x, jnp.eye(2, dtype=jnp.float32), precision=lax.Precision.HIGHEST)
        return jnp.where(y[..., 0] < big, y[..., 0], jnp.inf), jnp.round(y[..., 1]).astype(jnp.int32)

    branches = {p: via_dot for p in _DOT_BARRIER_PLATFORMS}
    return lax.platform_dependent(t, g, **branches, default=lambda t, g: (t, g))


def _matT_vec(mat, w: Vec):
    """mat^T w for mat (..., 3, 3) and w a 3-tuple of arrays broadcastable against mat[..., 0, 0]."""
    return tuple(mat[..., 0, k] * w[0] + mat[..., 1, k] * w[1] + mat[..., 2, k] * w[2] for k in range(3))


def _mat_vec(mat, w: Vec):
    return tuple(mat[..., k, 0] * w[0] + mat[..., k, 1] * w[1] + mat[..., k, 2] * w[2] for k in range(3))


def _occluded(spec: RenderSpec, gpos, gmat, P: Vec, L: Vec, tmax, exclude):
    """Any-hit test of the rays P + t L, 0 <= t < tmax (all (H, W)), against the rendered geoms
    other than ``exclude`` (the geom the ray starts on: every primitive is convex, so it cannot
    shadow itself, and skipping it avoids shadow acne without an offset)."""

    def body(occ, gtype, prm):
        pos, mat, gi, sz, valid = prm
        p = _matT_vec(mat, tuple(P[k] - pos[k] for k in range(3)))
        v = _matT_vec(mat, L)
        t = _HIT[gtype]((sz[0], sz[1], sz[2]), p, v, 0.0)
        return occ | (valid & (t < tmax) & (gi != exclude))

    return functools.reduce(jnp.logical_or, _fold_geoms(spec, (gpos, gmat), jnp.zeros(P[0].shape, bool), body))


def _static_table(spec: RenderSpec) -> np.ndarray:
    """Per rendered geom: size(3) type rgb(3) emission tex_on rgb1(3) rgb2(3) cell(3) origin(3) use3."""
    rows = []
    for i, gtype in enumerate(spec.geom_types):
        tx = spec.geom_textures[i]
        rows.append(
            [*spec.geom_sizes[i], float(gtype), *spec.geom_rgb[i], spec.geom_emission[i], float(tx is not None)]
            + list(tx.rgb1 if tx else (0.0, 0.0, 0.0))
            + list(tx.rgb2 if tx else (0.0, 0.0, 0.0))
            + list(tx.cell if tx else (1.0, 1.0, 1.0))
            + list(tx.origin if tx else (0.0, 0.0, 0.0))
            + [float(gtype != PLANE)]
        )
    return np.asarray(rows, dtype=np.float32)


def render(spec: RenderSpec, data) -> dict[str, jax.Array]:
    """Renders one view of an MJX ``Data`` (or anything with geom_xpos/geom_xmat/cam_xpos/cam_xmat).

    Returns dict(rgb=uint8 (H, W, 3), depth=float32 (H, W), segmentation=int32 (H, W)). Pure JAX:
    jit it, and vmap it over a batch of ``Data``.
    """
    H, W = spec.height, spec.width
    f32 = jnp.float32
    ids = np.asarray(spec.geom_ids, dtype=np.int32)
    cam_pos = jnp.asarray(data.cam_xpos, f32)[spec.camera_id]
    Rc = jnp.reshape(jnp.asarray(data.cam_xmat, f32)[spec.camera_id], (3, 3))

    # Camera-frame ray directions (x_j, y_i, -1): t along them is the depth.
    th = math.tan(math.radians(spec.fovy) / 2.0)
    x = jnp.asarray(((np.arange(W) + 0.5) / W * 2.0 - 1.0) * th * (W / H), f32)
    y = jnp.asarray((1.0 - (np.arange(H) + 0.5) / H * 2.0) * th, f32)
    dw = _mat_vec(Rc, (x[None, :], y[:, None], -jnp.ones((1, 1), f32)))  # world directions (H, W)

    bg_rgb = jnp.asarray(spec.background, f32)
    if len(ids) == 0:
        return dict(
            rgb=jnp.broadcast_to(jnp.round(jnp.clip(bg_rgb, 0, 1) * 255).astype(jnp.uint8), (H, W, 3)),
            depth=jnp.full((H, W), spec.background_depth, f32),
            segmentation=jnp.full((H, W), -1, jnp.int32),
        )

    gpos = jnp.asarray(data.geom_xpos, f32)[ids]  # (N, 3)
    gmat = jnp.reshape(jnp.asarray(data.geom_xmat, f32), (-1, 3, 3))[ids]  # (N, 3, 3)
    # Camera origin in each geom frame, and the camera->geom rotation B = mat^T Rc.
    o_l = jnp.stack(_matT_vec(gmat, tuple(cam_pos[k] - gpos[:, k] for k in range(3))), axis=-1)  # (N, 3)
    B = jnp.sum(gmat[:, :, :, None] * Rc[None, :, None, :], axis=1)  # (N, 3, 3), exact f32 (no matmul)

    best_t, best_g = _primary(spec, o_l, B, x, y)
    hit = best_t <= spec.zfar
    t = jnp.where(hit, best_t, 0.0)
    g = jnp.where(hit, best_g, 0)

    # Everything per pixel about the winning geom comes from one gather of a packed table.
    static = _static_table(spec)  # (N, S) numpy
    table = jnp.concatenate([o_l, B.reshape(-1, 9), gmat.reshape(-1, 9), jnp.asarray(static)], axis=1)
    G = jnp.take(table, g, axis=0)  # (H, W, 21 + S)
    col = lambda i: G[..., i]
    ol_g = tuple(col(k) for k in range(3))
    B_g = lambda i, j: col(3 + 3 * i + j)
    M_g = lambda i, j: col(12 + 3 * i + j)
    S0 = 21
    gsize = tuple(col(S0 + k) for k in range(3))
    gtype = col(S0 + 3).astype(jnp.int32)
    rgb_g = tuple(col(S0 + 4 + k) for k in range(3))
    emission = col(S0 + 7)

    # Local hit point and normal.
    dl = tuple(B_g(k, 0) * x[None, :] + B_g(k, 1) * y[:, None] - B_g(k, 2) for k in range(3))
    q = tuple(ol_g[k] + t * dl[k] for k in range(3))
    nl = _normalize(_normals_local(gtype, gsize, q))
    nw = tuple(M_g(i, 0) * nl[0] + M_g(i, 1) * nl[1] + M_g(i, 2) * nl[2] for i in range(3))
    facing = _dot(nw, dw) > 0  # seen from inside / behind: face the viewer
    nw = tuple(jnp.where(facing, -c, c) for c in nw)

    # Checker parity (0/1) of the hit point; the albedo is picked after the light sum below.
    has_tex = any(tx is not None for tx in spec.geom_textures)
    if has_tex:
        cells = [jnp.floor((q[k] - col(S0 + 18 + k)) / col(S0 + 15 + k)).astype(jnp.int32) for k in range(3)]
        idx_sum = cells[0] + cells[1] + jnp.where(col(S0 + 21) > 0, cells[2], 0)
        odd = (idx_sum & 1).astype(f32)

    # Shading: ambient + emission + sum over lights of diffuse * max(n.L, 0) [* spot * atten * shadow].
    Pw = tuple(cam_pos[k] + t * dw[k] for k in range(3))
    terms, coefs = [jnp.ones((H, W), f32), emission], [spec.ambient, (1.0, 1.0, 1.0)]
    for lt in spec.lights:
        if lt.kind == "headlight":
            Lw = (Rc[0, 2], Rc[1, 2], Rc[2, 2])  # towards the camera (+z), i.e. against the view
            factor, dist = 1.0, None
        elif lt.kind == "directional":
            Lw = tuple(-c for c in lt.direction)
            factor, dist = 1.0, None
        else:
            to_light = tuple(lt.position[k] - Pw[k] for k in range(3))
            dist = jnp.sqrt(_dot(to_light, to_light))
            Lw = tuple(c / jnp.maximum(dist, 1e-9) for c in to_light)
            a0, a1, a2 = lt.attenuation
            factor = 1.0 / jnp.maximum(a0 + a1 * dist + a2 * dist * dist, 1e-9)
            if lt.kind == "spot" and lt.cutoff < 180.0:
                cos_a = -_dot(Lw, lt.direction)
                inside = cos_a >= math.cos(math.radians(lt.cutoff))
                factor = factor * jnp.where(inside, jnp.maximum(cos_a, 0.0) ** lt.exponent, 0.0)
        lam = jnp.maximum(_dot(nw, Lw), 0.0) * factor
        if spec.shadows and lt.castshadow and lt.kind != "headlight":
            if dist is None:
                tmax, Ls = jnp.full((H, W), jnp.inf, f32), tuple(jnp.broadcast_to(c, (H, W)) for c in Lw)
            else:
                tmax, Ls = jnp.ones((H, W), f32), tuple(lt.position[k] - Pw[k] for k in range(3))
            occ = _occluded(spec, gpos, gmat, Pw, Ls, tmax, g)
            lam = jnp.where(occ, 0.0, lam)
        terms.append(lam)
        coefs.append(lt.diffuse)
    # intensity = ambient + emission + sum_l diffuse_l * lam_l, as one small matmul (exact at
    # HIGHEST precision) that also carries the checker parity through. Besides being the natural
    # form, the matmul makes XLA:CPU materialise the per-pixel normal/light/texture results instead
    # of re-evaluating them inside each colour channel's fusion (3-5x slower otherwise).
    coefs = [list(c) + [0.0] for c in coefs]
    if has_tex:
        terms.append(odd)
        coefs.append([0.0, 0.0, 0.0, 1.0])
    mixed = jnp.einsum(
        "hwl,lc->hwc", jnp.stack(terms, axis=-1), jnp.asarray(coefs, f32), precision=lax.Precision.HIGHEST
    )
    intensity = mixed[..., :3]
    albedo = jnp.stack(rgb_g, axis=-1)
    if has_tex:
        c1 = jnp.stack([col(S0 + 9 + k) for k in range(3)], axis=-1)
        c2 = jnp.stack([col(S0 + 12 + k) for k in range(3)], axis=-1)
        tex_rgb = jnp.where(mixed[..., 3:] > 0.5, c1, c2)
        albedo = jnp.where((col(S0 + 8) > 0)[..., None], tex_rgb, albedo)
    colour = albedo * intensity
    colour = jnp.where(hit[..., None], colour, jnp.asarray(spec.background, f32))
    rgb = jnp.round(jnp.clip(colour, 0.0, 1.0) * 255.0).astype(jnp.uint8)
    depth = jnp.where(hit, best_t, spec.background_depth).astype(f32)
    seg = jnp.where(hit, jnp.asarray(ids)[g], -1).astype(jnp.int32)
    return dict(rgb=rgb, depth=depth, segmentation=seg)


def render_batch(spec: RenderSpec, data) -> dict[str, jax.Array]:
    """``render`` mapped over the leading axis of a batched ``Data``."""
    return jax.vmap(lambda d: render(spec, d))(data)
