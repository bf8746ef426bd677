"""The pure-JAX renderer against MuJoCo's own OpenGL renderer and its C ray caster (mj_ray)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: MuJoCo's offscreen renderer on CPU

import functools  # noqa: E402

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from mujoco import mjx  # noqa: E402

from cronus_jax.sim.render import BOX, CAPSULE, CYLINDER, ELLIPSOID, PLANE, SPHERE, Light, RenderSpec, ray_geom, render  # noqa: E402
from cronus_jax.sim.scenes import PRIMITIVE_BODIES, mujoco_render, primitives_xml  # noqa: E402

VIEWS = {"cam0": (224, 224), "cam1": (160, 224)}  # cam1 is not square: the aspect ratio is exercised too


def _geom_id(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


def _put(model, data):
    return jax.device_put(mjx.put_data(model, data, impl="jax"))


@pytest.fixture(scope="module")
def scene():
    model = mujoco.MjModel.from_xml_string(primitives_xml())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.fixture(scope="module")
def views(scene):
    """Per camera: the spec, its jitted render, our images and MuJoCo's (rgb, depth, segmentation)."""
    model, data = scene
    dx = _put(model, data)
    out = {}
    for cam, (h, w) in VIEWS.items():
        spec = RenderSpec.from_model(model, cam, h, w)
        fn = jax.jit(functools.partial(render, spec))
        ours = jax.tree.map(np.asarray, fn(dx))
        out[cam] = dict(spec=spec, fn=fn, ours=ours, ref=mujoco_render(model, data, cam, h, w))
    return dx, out


@pytest.mark.parametrize("cam", list(VIEWS))
def test_segmentation_and_depth_match_mujoco(scene, views, cam):
    model, _ = scene
    v = views[1][cam]
    ours, (_, depth, seg) = v["ours"], v["ref"]
    h, w = VIEWS[cam]
    assert ours["rgb"].shape == (h, w, 3) and ours["rgb"].dtype == np.uint8
    assert ours["depth"].shape == (h, w) and ours["depth"].dtype == np.float32
    assert ours["segmentation"].shape == (h, w) and ours["segmentation"].dtype == np.int32

    agree = np.mean(ours["segmentation"] == seg)
    print(f"{cam}: segmentation agrees on {agree:.4%} of pixels")
    assert agree >= 0.98
    visible = {_geom_id(model, n) for n in ("floor", *PRIMITIVE_BODIES)}
    assert set(np.unique(seg)) - {-1} <= visible
    assert set(np.unique(ours["segmentation"])) == set(np.unique(seg))  # the hidden group-3 and alpha-0 geoms are skipped

    same = (ours["segmentation"] == seg) & (seg >= 0)
    err = np.abs(ours["depth"] - depth)[same]
    print(f"{cam}: depth |ours - MuJoCo| on {same.sum()} pixels: median {np.median(err):.2e} m, p99 {np.percentile(err, 99):.2e} m")
    assert np.median(err) < 1e-3 and np.percentile(err, 99) < 1e-2
    assert np.all(ours["depth"][ours["segmentation"] < 0] == np.float32(v["spec"].zfar))  # background at zfar, as MuJoCo


@pytest.mark.parametrize("cam", list(VIEWS))
def test_rgb_is_the_geom_colour_times_the_shading(scene, views, cam):
    model, _ = scene
    v = views[1][cam]
    spec, ours, (rgb_ref, _, seg_ref) = v["spec"], v["ours"], v["ref"]
    seg = ours["segmentation"]
    assert np.all(ours["rgb"][seg < 0] == 0)  # black background, as MuJoCo without a skybox
    amb = spec.ambient[0]
    lit = amb + sum(l.diffuse[0] for l in spec.lights)
    for name in PRIMITIVE_BODIES:
        g = _geom_id(model, name)
        mask = (seg == g) & (seg_ref == g)
        assert mask.sum() > 50, name
        albedo = np.asarray(spec.geom_rgb[spec.geom_ids.index(g)])
        ours_mean = ours["rgb"][mask].mean(0) / 255.0
        cos = ours_mean @ albedo / np.linalg.norm(ours_mean) / np.linalg.norm(albedo)
        scale = np.linalg.norm(ours_mean) / np.linalg.norm(albedo)
        assert cos > 0.999 and amb - 0.01 <= scale <= lit + 0.01, (name, cos, scale)
        # Same lights, no specular: MuJoCo's fixed-function shading gives nearly the same colours.
        diff = np.abs(ours["rgb"][mask].mean(0) - rgb_ref[mask].mean(0))
        assert diff.max() < 8.0, (name, diff)
    # Checker floor: light cells are grey (R ~ B), dark cells bluish (R/B ~ 0.6), whatever the shading.
    floor = (seg == _geom_id(model, "floor")) & (seg_ref == seg)
    light = lambda img: img[..., 0].astype(float) > 0.8 * img[..., 2].astype(float)  # noqa: E731
    agree = np.mean(light(ours["rgb"])[floor] == light(rgb_ref)[floor])
    print(f"{cam}: checker cells agree with MuJoCo's texture on {agree:.2%} of floor pixels")
    assert agree > 0.95


def _posed(model, seed):
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(model)
    for name in PRIMITIVE_BODIES:
        j = model.body_jntadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)]
        a = model.jnt_qposadr[j]
        d.qpos[a : a + 2] += rng.uniform(-0.15, 0.15, 2)
        q = rng.normal(size=4)
        d.qpos[a + 3 : a + 7] = q / np.linalg.norm(q)
    mujoco.mj_forward(model, d)
    return d


def _assert_same_images(a, b):
    assert np.array_equal(a["segmentation"], b["segmentation"])
    np.testing.assert_allclose(a["depth"], b["depth"], rtol=1e-4, atol=1e-4)  # float32 at silhouettes
    assert np.abs(a["rgb"].astype(int) - b["rgb"].astype(int)).max() <= 1


def test_vmap_over_posed_datas_equals_single_renders(scene, views):
    model, _ = scene
    v = views[1]["cam0"]
    datas = [_put(model, _posed(model, s)) for s in range(3)]
    batch = jax.tree.map(lambda *xs: np.stack(xs), *datas)
    batched = jax.tree.map(np.asarray, jax.jit(jax.vmap(functools.partial(render, v["spec"])))(batch))
    assert batched["rgb"].shape == (3, *VIEWS["cam0"], 3)
    singles = [jax.tree.map(np.asarray, v["fn"](d)) for d in datas]
    for i, single in enumerate(singles):
        _assert_same_images(jax.tree.map(lambda x: x[i], batched), single)
    assert not np.array_equal(singles[0]["segmentation"], singles[1]["segmentation"])  # the poses differ


def test_jit_equals_eager(views):
    dx, vs = views
    v = vs["cam1"]
    _assert_same_images(jax.tree.map(np.asarray, render(v["spec"], dx)), v["ours"])


def test_hard_shadows_match_mj_ray(scene):
    """With shadows on, a floor pixel is lit exactly when MuJoCo's ray caster sees the light from it."""
    model, data = scene
    h, w = 120, 160
    light = Light(kind="directional", direction=(0.5, 0.3, -1.0), diffuse=(0.6, 0.6, 0.6))
    spec = RenderSpec.from_model(model, "cam0", h, w, lights=[light], ambient=0.2, shadows=True, textures={"floor": None})
    out = jax.tree.map(np.asarray, jax.jit(functools.partial(render, spec))(_put(model, data)))
    floor = np.argwhere(out["segmentation"] == _geom_id(model, "floor"))
    # Floor points from our depth and MuJoCo's camera pose; shadow rays through mj_ray.
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "cam0")
    th = np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    R = data.cam_xmat[cam].reshape(3, 3)
    to_light = -np.asarray(light.direction)
    groups = np.array([1, 1, 1, 0, 0, 0], np.uint8)
    geomid = np.zeros(1, np.int32)
    lit_ref = np.zeros(len(floor), bool)
    for k, (i, j) in enumerate(floor):
        d_cam = np.array([((j + 0.5) / w * 2 - 1) * th * w / h, (1 - (i + 0.5) / h * 2) * th, -1.0])
        p = data.cam_xpos[cam] + out["depth"][i, j] * (R @ d_cam) + np.array([0, 0, 1e-6])
        # bodyexclude=0, the world body: mj_ray would hit the alpha-0 'clear' box, which is not rendered.
        lit_ref[k] = mujoco.mj_ray(model, data, p, to_light, groups, 1, 0, geomid) < 0
    level = out["rgb"][floor[:, 0], floor[:, 1], 0].astype(float) / 255.0
    n_dot_l = to_light[2] / np.linalg.norm(to_light)
    np.testing.assert_allclose(level[~lit_ref], 0.2, atol=1 / 255)
    lit_ours = level > 0.2 + 0.3 * n_dot_l * 0.6
    agree = np.mean(lit_ours == lit_ref)
    print(f"shadows: {np.mean(~lit_ref):.1%} of floor pixels shadowed; agreement with mj_ray {agree:.3%}")
    assert np.mean(~lit_ref) > 0.02 and agree > 0.99
    np.testing.assert_allclose(level[lit_ours], 0.2 + 0.6 * n_dot_l, atol=1 / 255)


GEOMS = {
    "plane_infinite": (PLANE, (0.0, 0.0, 0.1)),
    "plane_finite": (PLANE, (0.6, 0.4, 0.1)),
    "sphere": (SPHERE, (0.3, 0.0, 0.0)),
    "capsule": (CAPSULE, (0.2, 0.35, 0.0)),
    "ellipsoid": (ELLIPSOID, (0.4, 0.2, 0.3)),
    "cylinder": (CYLINDER, (0.25, 0.3, 0.0)),
    "box": (BOX, (0.3, 0.2, 0.4)),
}


@pytest.mark.parametrize("name", list(GEOMS))
def test_ray_geom_matches_mj_ray(name):
    gtype, size = GEOMS[name]
    rng = np.random.default_rng(list(GEOMS).index(name))
    pos = rng.normal(size=3) * 0.3
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    kind = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", ELLIPSOID: "ellipsoid", CYLINDER: "cylinder", BOX: "box"}[gtype]
    xml = (
        f'<mujoco><worldbody><geom type="{kind}" size="{" ".join(map(str, size))}" '
        f'pos="{" ".join(map(str, pos))}" quat="{" ".join(map(str, quat))}"/></worldbody></mujoco>'
    )
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    n = 1000
    # Origins 1.5-3 m away in all directions, aimed at points in and around the geom, with
    # unnormalised directions (distances are in units of |vec|, as in mj_ray).
    u = rng.normal(size=(n, 3))
    pnt = pos + u / np.linalg.norm(u, axis=1, keepdims=True) * rng.uniform(1.5, 3.0, (n, 1))
    ext = np.array([size[0] or 1.0, size[1] or 1.0, 0.01]) if gtype == PLANE else np.maximum(size, 0.05)
    target = pos + (data.geom_xmat[0].reshape(3, 3) @ (rng.uniform(-1.3, 1.3, (n, 3)) * ext).T).T
    vec = (target - pnt) * rng.uniform(0.5, 2.0, (n, 1))
    ref = np.zeros(n)
    ref_n = np.zeros((n, 3))
    geomid = np.zeros(1, np.int32)
    for i in range(n):
        nrm = np.zeros(3)
        ref[i] = mujoco.mj_ray(model, data, pnt[i], vec[i], None, 1, -1, geomid, nrm)
        ref_n[i] = nrm
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    dist, normal = jax.jit(ray_geom, static_argnums=0)(
        gtype, f32(model.geom_size[0]), f32(data.geom_xpos[0]), f32(data.geom_xmat[0]), f32(pnt), f32(vec)
    )
    dist, normal = np.asarray(dist), np.asarray(normal)
    hit_ref, hit = ref >= 0, np.isfinite(dist)
    assert 0.05 < hit_ref.mean() < 0.95, hit_ref.mean()  # both hits and misses are exercised
    assert np.array_equal(hit, hit_ref), np.flatnonzero(hit != hit_ref)[:10]
    err = np.abs(dist[hit] - ref[hit])
    print(f"{name}: {hit.sum()}/{n} rays hit; max |dist - mj_ray| = {err.max():.2e}")
    assert np.all(err <= 1e-4 * np.maximum(1.0, ref[hit]))
    assert np.min(np.sum(normal[hit] * ref_n[hit], axis=1)) > 0.999


def test_spec_errors_and_hashing(scene):
    model, _ = scene
    with pytest.raises(ValueError) as e:
        RenderSpec.from_model(model, "wrist")
    msg = str(e.value)
    assert msg == "Camera 'wrist' is not in the model; the cameras that exist are: 'cam0', 'cam1'."
    with pytest.raises(ValueError, match="out of range"):
        RenderSpec.from_model(model, 5)
    a, b = RenderSpec.from_model(model, "cam1", 32, 48), RenderSpec.from_model(model, 1, 32, 48)
    assert a == b and hash(a) == hash(b)  # static: usable as a jit static argument
    floor = a.geom_ids.index(_geom_id(model, "floor"))
    tex = a.geom_textures[floor]  # the builtin checker, 4 repeats per 2 m, texuniform: 0.25 m cells
    assert tex is not None and tex.cell[:2] == (0.25, 0.25) and tex.origin[:2] == (-1.5, -1.5)
    mesh = mujoco.MjModel.from_xml_string(
        '<mujoco><asset><mesh name="m" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset><worldbody>'
        '<geom type="mesh" mesh="m"/><camera name="c"/></worldbody></mujoco>'
    )
    with pytest.warns(UserWarning, match="unsupported type"):
        RenderSpec.from_model(mesh, "c")
    with pytest.raises(ValueError, match="unsupported type"):
        RenderSpec.from_model(mesh, "c", unsupported="raise")
