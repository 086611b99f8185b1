"""The stored camera against MuJoCo itself: where points appear in rendered images, and what depth MuJoCo's
ray caster measures."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from r2diff.data import camera as C
from r2diff.data import sim

SIZE = 128
# "corner" is mounted upside down (its image gets turned); "topview" is upright.
CAMERAS = ["corner", "corner2", "topview"]


@pytest.fixture(scope="module")
def scene():
    env = sim.make_env("push-v3", "corner", SIZE)
    obs = sim.reset_to(env, sim.sample_rand_vec(env, 11))
    points = {"object": sim.object_pos(obs), "goal": sim.goal_pos(env), "hand": sim.hand_pos(env)}
    yield env, points
    env.close()


def _marker_centroid(env, camera_name, point):
    """Render only a 3 cm sphere placed at `point` with MuJoCo's own renderer (segmentation, raw
    orientation) and return the centroid of its pixels."""
    model, data = env.model, env.data
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
    saved = model.site_pos[site].copy(), model.site_size[site].copy(), model.site_rgba[site].copy(), \
        model.site_type[site]
    model.site_pos[site], model.site_size[site] = point, [0.03, 0.03, 0.03]
    model.site_rgba[site], model.site_type[site] = [0, 1, 0, 1], mujoco.mjtGeom.mjGEOM_SPHERE
    mujoco.mj_forward(model, data)
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    option.sitegroup[:] = 0
    option.sitegroup[model.site_group[site]] = 1
    renderer = mujoco.Renderer(model, SIZE, SIZE)
    try:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera=camera_name, scene_option=option)
        seg = renderer.render()
    finally:
        renderer.close()
        model.site_pos[site], model.site_size[site], model.site_rgba[site], model.site_type[site] = saved
        mujoco.mj_forward(model, data)
    mask = (seg[..., 0] == site) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_SITE))
    assert mask.sum() > 3, "the marker is not visible"
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean(), rows.mean()])


@pytest.mark.parametrize("camera_name", CAMERAS)
def test_known_points_project_where_mujoco_draws_them(scene, camera_name):
    env, points = scene
    cam = C.camera_model(env.model, env.data, camera_name, SIZE, SIZE)
    turned = C.is_upside_down(env.data, C.camera_id(env.model, camera_name))
    assert turned == (camera_name != "topview")
    for name, point in points.items():
        raw = _marker_centroid(env, camera_name, point)
        # The stored image is the raw one turned 180 degrees when the camera is upside down.
        expected = (SIZE - 1) - raw if turned else raw
        uv = cam.project(point)[:2]
        assert np.abs(uv - expected).max() <= 2.0, f"{name}: projected {uv}, drawn at {expected}"


@pytest.mark.parametrize("camera_name", CAMERAS)
def test_backprojection_inverts_projection(scene, camera_name):
    env, points = scene
    cam = C.camera_model(env.model, env.data, camera_name, SIZE, SIZE)
    world = np.stack(list(points.values()))
    assert np.abs(cam.backproject(cam.project(world)) - world).max() <= 1e-4
    # The projected depth is the point's distance along the camera's viewing axis (MuJoCo's -z).
    cam_id = C.camera_id(env.model, camera_name)
    axis = -env.data.cam_xmat[cam_id].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(cam.project(world)[:, 2], (world - env.data.cam_xpos[cam_id]) @ axis, atol=1e-9)
    assert np.linalg.det(cam.rotation) == pytest.approx(1.0)


def test_stored_image_is_the_raw_render_turned(scene):
    env, _ = scene
    rgb, _ = C.render_rgbd(env, "corner")
    renderer = mujoco.Renderer(env.model, SIZE, SIZE)
    try:
        renderer.update_scene(env.data, camera="corner")
        raw = renderer.render()
    finally:
        renderer.close()
    assert np.abs(rgb.astype(int) - raw[::-1, ::-1].astype(int)).mean() < 2.0
    assert np.abs(rgb.astype(int) - raw.astype(int)).mean() > 10.0


def _ray_depths(env, cam, pixels):
    """Camera z of the first visible geom along each pixel's ray, by MuJoCo's ray caster (None: no hit)."""
    origin = -cam.rotation.T @ cam.translation
    visible_groups = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # MuJoCo's default rendered geom groups
    hits = []
    for u, v in pixels:
        direction = cam.backproject(np.array([u, v, 1.0])) - origin
        geom = np.array([-1], dtype=np.int32)
        distance = mujoco.mj_ray(env.model, env.data, origin, direction, visible_groups, 1, -1, geom)
        hits.append(None if distance < 0 else (cam.world_to_camera(origin + distance * direction)[2], geom[0]))
    return hits


@pytest.mark.parametrize("camera_name", ["corner", "topview"])
def test_stored_depth_is_camera_z_in_metres(camera_name):
    env = sim.make_env("push-v3", camera_name, SIZE)
    try:
        obs = sim.reset_to(env, sim.sample_rand_vec(env, 11))
        env.model.site_rgba[:, 3] = 0  # sites are drawn but invisible to the ray caster: hide them
        _, depth = C.render_rgbd(env, camera_name)
        cam = C.camera_model(env.model, env.data, camera_name, SIZE, SIZE)
        assert depth.dtype == np.float32 and np.all(depth > 0)
        # The known point: the ray through the object's projected centre must hit the object itself.
        u, v = np.round(cam.project(sim.object_pos(obs))[:2]).astype(int)
        (z, geom), = _ray_depths(env, cam, [(u, v)])
        assert env.model.geom(geom).name == "objGeom"
        assert depth[v, u] == pytest.approx(z, abs=2e-3)
        # Everywhere: visual meshes and the ray caster's geoms differ by millimetres at grazing angles
        # (the corner camera), but most pixels agree to well under a millimetre.
        grid = [(u, v) for v in range(4, SIZE, 12) for u in range(4, SIZE, 12)]
        errors = [abs(depth[v, u] - hit[0]) for (u, v), hit in zip(grid, _ray_depths(env, cam, grid)) if hit]
        assert len(errors) > len(grid) // 2
        assert np.median(errors) < (5e-3 if camera_name == "corner" else 1e-4)
    finally:
        env.close()


def test_unknown_camera_is_named(scene):
    env, _ = scene
    with pytest.raises(ValueError, match="no camera named 'nope'.*corner"):
        C.camera_model(env.model, env.data, "nope", SIZE, SIZE)
