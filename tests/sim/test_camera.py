"""The simulated camera (issue 12): 640x480 RealSense-class, table in the cloud, clouds clipped to the
workspace box, the OpenCV back-projection the service shares, seeded depth noise recorded in the
spec. Real pybullet renders, no mocks."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from planners.camera import backproject, in_box, project
from sim.scene import KEEP_HALF, SceneSpec, build_scene
from sim.world import WORKSPACE, Camera, CameraSpec, DepthNoise

from tests.sim.conftest import BOX


def _scene(camera: CameraSpec, objects=(BOX,), seed: int = 0):
    return build_scene(SceneSpec(seed=seed, object_set="pybullet", objects=objects, camera=camera))


@pytest.fixture(scope="module")
def tilted():
    """The 5 cm cube seen from the steepest sampled tilt (35 deg) and an arbitrary azimuth."""
    cam = CameraSpec(distance=0.9, tilt=math.radians(35.0), azimuth=0.6)
    scene = _scene(cam)
    yield scene, scene.render()
    scene.world.close()


def test_default_camera_is_realsense_class():
    c = CameraSpec()
    assert (c.width, c.height) == (640, 480) and c.noise is None
    assert c.mm_per_pixel_at_1m == pytest.approx(1.60, abs=0.01)
    # the box spans the square a scene keeps its objects in
    assert WORKSPACE[0] == WORKSPACE[1] == -KEEP_HALF and WORKSPACE[3] == WORKSPACE[4] == KEEP_HALF
    assert c.workspace == WORKSPACE


def test_cloud_contains_the_table_around_the_object(tilted):
    _, data = tilted
    assert set(np.unique(data.labels)) == {-1, 0}
    assert (data.labels == 0).sum() > 1000  # the cube's faces at ~1.5 mm/px
    table = data.points[data.labels == -1].astype(np.float64)
    assert np.abs(table[:, 2]).max() < 1e-5  # the plane z = 0, exactly
    # table on every side of the cube, within a crop radius of its centre
    r = np.linalg.norm(table[:, :2], axis=1)
    ring = table[(r > 0.05) & (r < 0.1)]
    sector = np.floor((np.arctan2(ring[:, 1], ring[:, 0]) + np.pi) / (np.pi / 4)).astype(int) % 8
    assert np.bincount(sector, minlength=8).min() > 500
    assert (np.linalg.norm(data.points[:, :2], axis=1) <= 0.1).sum() > 3 * (data.labels == 0).sum()


def test_renderer_cloud_is_the_shared_backprojection_of_its_depth(tilted):
    scene, data = tilted
    cam = scene.spec.camera
    assert data.depth.dtype == np.float32 and data.depth.shape == (480, 640)
    pts, valid = backproject(data.depth, data.K, data.T_world_camera, max_range=cam.far)
    keep = in_box(pts, cam.workspace)
    assert pts[keep].astype(np.float32).tobytes() == data.points.tobytes()
    v, u = np.nonzero(valid)
    np.testing.assert_array_equal(np.c_[u, v][keep], data.pixels)
    # round trip: projecting the cloud with K and T lands on each point's own pixel, at its depth
    uv, z = project(data.points, data.K, data.T_world_camera)
    np.testing.assert_allclose(uv, data.pixels, atol=2e-3)
    np.testing.assert_allclose(z, data.depth[data.pixels[:, 1], data.pixels[:, 0]], rtol=1e-5)


def _off_surface(data, K, cube_uid) -> tuple[float, float]:
    """Back-project ``data.depth`` with ``K``: (largest |z| of the table's points, largest distance
    of the cube's points from its faces or outside its extents), metres."""
    pts, valid = backproject(data.depth, K, data.T_world_camera, max_range=2.0)
    seg = data.segmentation[valid]
    q = pts[seg == cube_uid] - np.array([0.0, 0.0, 0.025])  # cube frame: axis-aligned, 5 cm
    on_face = np.min(np.abs(np.abs(q) - 0.025), axis=1)
    outside = np.max(np.abs(q), axis=1) - 0.025
    return float(np.abs(pts[seg != cube_uid, 2]).max()), float(max(on_face.max(), outside.max()))


def test_pixel_convention_puts_points_on_the_known_geometry(tilted):
    """Independent of how the cloud was made: the image's depth, back-projected through pixel
    (u, v) with the renderer's K, lands on the table plane and on the cube's faces. The table's
    slope runs along v, the cube's side faces along u, so both principal-point coordinates are
    tested; the pixel-centre convention (u + 0.5, v + 0.5) misses by ~0.5 mm."""
    scene, data = tilted
    cube = scene.bodies[0].uid
    table, box = _off_surface(data, data.K, cube)
    assert table < 1e-5 and box < 1e-5
    for shift in ((-0.5, 0.0), (0.0, 0.5)):  # what u + 0.5 / v + 0.5 against this K would mean
        K = data.K.copy()
        K[:2, 2] += shift
        assert max(_off_surface(data, K, cube)) > 2e-4


def test_workspace_box_bounds_every_cloud():
    spec = CameraSpec(distance=0.75, tilt=math.radians(5.0))  # closest, steepest view: the most points
    scene = _scene(spec)
    try:
        full = scene.render()
        assert in_box(full.points, spec.workspace).all()
        assert 40_000 < len(full.points) < 200_000  # the service's max_points
        small = scene.render(dataclasses.replace(spec, workspace=(-0.05, -0.05, -0.01, 0.05, 0.05, 0.2)))
        assert in_box(small.points, (-0.05, -0.05, -0.01, 0.05, 0.05, 0.2)).all()
        assert 0 < len(small.points) < len(full.points) and (small.labels == 0).sum() == (full.labels == 0).sum()
        unclipped = scene.render(dataclasses.replace(spec, workspace=None))
        assert len(unclipped.points) > 1.5 * len(full.points)  # the infinite plane, out to the frame's edge
    finally:
        scene.world.close()
    with pytest.raises(ValueError, match="workspace"):
        CameraSpec(workspace=(0.1, -0.2, 0.0, -0.1, 0.2, 0.5))


def test_depth_noise_is_seeded_per_scene_and_frame_and_recorded():
    noise = DepthNoise(sigma_at_1m=0.0015, edge_jump=0.01, edge_dropout=0.5, seed=3)
    cam = CameraSpec(distance=1.0, tilt=math.radians(20.0), noise=noise)
    spec = SceneSpec(seed=5, object_set="pybullet", objects=(BOX,), camera=cam)
    d = json.loads(spec.to_json())["camera"]
    assert d["noise"] == {"sigma_at_1m": 0.0015, "edge_jump": 0.01, "edge_dropout": 0.5, "seed": 3}
    assert SceneSpec.from_json(spec.to_json()) == spec
    a, b = build_scene(spec), build_scene(SceneSpec.from_json(spec.to_json()))
    try:
        fa, fb = a.render(), b.render()
        assert fa.points.tobytes() == fb.points.tobytes() and np.array_equal(fa.labels, fb.labels)
        assert fa.points.tobytes() != a.render().points.tobytes()  # the next frame is a new draw
        clean = a.render(dataclasses.replace(cam, noise=None))
    finally:
        a.world.close()
        b.world.close()
    other = _scene(dataclasses.replace(cam, noise=dataclasses.replace(noise, seed=4)), seed=5)
    try:
        assert other.render().points.tobytes() != fa.points.tobytes()
    finally:
        other.world.close()
    # axial sigma 1.5 mm x z^2 at ~1 m: the table's height spread, and some outline pixels dropped
    z = fa.points[fa.labels == -1, 2]
    assert 0.0008 < z.std() < 0.0025
    assert (fa.labels == 0).sum() < (clean.labels == 0).sum()
    assert ((fa.depth == 0) & (clean.depth > 0)).sum() > 50  # edge dropout
    for bad in ({"sigma_at_1m": -0.001}, {"edge_dropout": 1.5}, {"edge_jump": 0.0}, {"seed": -1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            DepthNoise(**bad)


def test_v1_specs_load_and_can_be_seen_with_the_new_camera():
    """data v1 stored 320x240 cameras without a workspace or noise field."""
    v1 = {"distance": 1.06, "tilt": 0.45, "azimuth": 0.81, "target": [0.0, 0.0, 0.0], "width": 320,
          "height": 240, "fov_deg": 45.0, "near": 0.1, "far": 2.0}
    old = CameraSpec.from_dict(v1)
    assert (old.width, old.fov_deg, old.workspace, old.noise) == (320, 45.0, WORKSPACE, None)
    new = old.with_sensor(CameraSpec())
    assert (new.distance, new.tilt, new.azimuth, new.target) == (1.06, 0.45, 0.81, (0.0, 0.0, 0.0))
    assert new.sensor_dict() == CameraSpec().sensor_dict()
    spec = SceneSpec(seed=0, object_set="pybullet", objects=(BOX,), camera=old)
    assert spec.with_sensor(CameraSpec()).camera == new
    with pytest.raises(ValueError, match="sensor"):
        old.with_sensor(v1)


def test_camera_pose_is_the_one_the_image_was_drawn_from(tilted):
    scene, data = tilted
    cam = scene.spec.camera
    T = data.T_world_camera
    np.testing.assert_allclose(T[:3, 3], cam.eye, atol=1e-5)
    fwd = -cam.eye / np.linalg.norm(cam.eye)  # towards the target at the origin
    np.testing.assert_allclose(T[:3, 2], fwd, atol=1e-5)  # z forward
    assert np.allclose(Camera(scene.world, cam).K, data.K)
