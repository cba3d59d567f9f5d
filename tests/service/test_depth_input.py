"""Depth-frame input (issue 16 item 1): a frame rendered by the simulator, sent as depth + K +
T_world_camera + mask, gives the same crops, scores and plans as the cloud + labels the simulator
back-projected from the same frame; bad frames are 422s naming the field."""
from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from clients import AsyncGraspClient, GraspClient, wire
from service.main import create_app
from tests.service.conftest import small_settings
from tests.service.helpers import NO_SCENE_TESTS, top_down_poses

_CEM = {"iterations": 1, "samples": 8, "seeds_per_crop": 8}


@pytest.fixture(scope="module")
def app_client(tiny_weights):
    # a full 320x240 frame is ~40k points and a JSON body of a few MB: above the shared test limits
    with TestClient(create_app(small_settings(tiny_weights, max_points=100_000, max_body_mb=16.0))) as c:
        yield c


def _post(client, path, body, binary):
    if binary:
        r = client.post(path, content=wire.pack(body), headers={"Content-Type": wire.MSGPACK, "Accept": wire.JSON})
    else:
        r = client.post(path, content=json.dumps(_lists(body)), headers={"Content-Type": "application/json"})
    return r


def _lists(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _lists(x) for k, x in v.items()}
    return v


def _depth_body(data, mask, **kw):
    return {"depth": data.depth, "intrinsics": data.K.tolist(), "camera_pose": data.T_world_camera.tolist(),
            "mask": mask, **kw}


def test_depth_frame_equals_its_cloud_crops_scores_and_plan(app_client, frame):
    data, mask, labels = frame
    assert len(data.points) > 20_000 and set(np.unique(labels)) == {-1, 1, 2, 3}
    r_cloud = _post(app_client, "/encode", {"points": data.points, "labels": labels}, binary=True)
    r_bin = _post(app_client, "/encode", _depth_body(data, mask, workspace=list(data_workspace())), binary=True)
    r_json = _post(app_client, "/encode", _depth_body(data, mask, workspace=list(data_workspace())), binary=False)
    assert r_cloud.status_code == r_bin.status_code == r_json.status_code == 200, (r_bin.text, r_json.text)
    c, b, j = r_cloud.json(), r_bin.json(), r_json.json()
    assert c["crop_source"] == b["crop_source"] == "labels"
    assert len(c["crops"]) == 3
    # same crops: centres bit-identical (same float32 points), same raw point counts
    assert b["crops"] == c["crops"] and j["crops"] == c["crops"]
    assert b["observation"] == {"source": "depth", "pixels": 320 * 240, "valid_pixels": b["observation"]["valid_pixels"],
                                "points": len(data.points)}
    assert b["observation"]["valid_pixels"] > len(data.points)  # the workspace box clipped the far floor
    sessions = [d["session_id"] for d in (c, b, j)]
    info = [app_client.get(f"/sessions/{s}").json() for s in sessions]
    assert info[0]["scene_points"] == info[1]["scene_points"] == info[2]["scene_points"] > 0
    assert info[0]["plane"] == info[1]["plane"]

    poses = np.concatenate([top_down_poses(np.random.default_rng(k), 8, center=cr["center"], spread=0.01)
                            for k, cr in enumerate(c["crops"])])
    scores = [_post(app_client, "/score", {"session_id": s, "poses": poses}, binary=True).json() for s in sessions]
    for d in scores[1:]:
        for k in ("quality", "collision", "score"):
            np.testing.assert_allclose(d[k], scores[0][k], atol=1e-6)
    assert np.ptp(scores[0]["score"]) > 0  # the poses are told apart, so equality means something

    plans = [_post(app_client, "/plan", {"session_id": s, "cem": _CEM, "admissibility": NO_SCENE_TESTS, "seed": 3},
                   binary=True).json() for s in sessions]
    g0 = plans[0]["grasps"]
    assert len(g0) == 5
    for p in plans[1:]:
        np.testing.assert_allclose([g["matrix"] for g in p["grasps"]], [g["matrix"] for g in g0], atol=1e-6)
        np.testing.assert_allclose([g["score"] for g in p["grasps"]], [g["score"] for g in g0], atol=1e-6)


def data_workspace():
    from sim.world import WORKSPACE

    return WORKSPACE


def test_uint16_millimetres_and_sdk_sync_async(app_client, frame):
    data, mask, labels = frame
    mm = np.round(data.depth * 1000.0).astype(np.uint16)
    packed = wire.encode_array(mm)
    assert packed["dtype"] == "<u2" and len(packed["data"]) == 2 * mm.size
    with GraspClient("http://testserver", transport=app_client._transport) as sdk:
        s_mm = sdk.encode_depth(mm, data.K, data.T_world_camera, mask=mask, depth_scale=0.001,
                                workspace=data_workspace())
        s_cloud = sdk.encode(data.points, labels=labels)
        plan = sdk.plan_depth(data.depth, data.K, data.T_world_camera, mask=mask, workspace=data_workspace(),
                              cem=_CEM, admissibility=NO_SCENE_TESTS, target=2, top_k=3)
    # millimetre rounding moves points by <= 0.5 mm along the ray: crops move by less than that
    c_mm, c_cloud = s_mm.centers, s_cloud.centers
    assert np.abs(c_mm - c_cloud).max() < 5e-4
    assert s_mm.observation["points"] == pytest.approx(len(data.points), rel=0.01)
    # target 2 = the second cube: every grasp is on its crop, and near it
    assert plan.target_crop is not None and len(plan) == 3
    k = plan.target_crop
    assert all(g.crop == k for g in plan.grasps)
    assert np.linalg.norm(plan.session.centers[k][:2] - [0.09, 0.05]) < 0.02
    # pre-grasp: 5 cm back along the approach axis, same orientation
    g = plan.best
    np.testing.assert_allclose(g.pre_grasp[:3, :3], g.matrix[:3, :3], atol=1e-6)
    np.testing.assert_allclose(g.pre_grasp[:3, 3], g.matrix[:3, 3] - 0.05 * g.matrix[:3, 2], atol=1e-6)

    import asyncio

    import httpx

    async def run():
        async with AsyncGraspClient("http://testserver", transport=httpx.ASGITransport(app_client.app)) as a:
            return await a.encode_depth(data.depth, data.K, data.T_world_camera, mask=mask, workspace=data_workspace())

    s_async = asyncio.run(run())
    np.testing.assert_array_equal(s_async.centers, c_cloud)


def test_target_world_point_and_errors(app_client, frame):
    data, mask, labels = frame
    s = _post(app_client, "/encode", {"points": data.points, "labels": labels}, binary=True).json()
    centres = np.array([c["center"] for c in s["crops"]])
    duck = int(np.argmin(np.linalg.norm(centres[:, :2] - [-0.08, -0.06], axis=1)))
    # a point a little off the duck, nearer to it than to anything else
    body = {"session_id": s["session_id"], "cem": _CEM, "admissibility": NO_SCENE_TESTS,
            "target": [-0.06, -0.08, 0.02], "top_k": 2}
    r = _post(app_client, "/plan", body, binary=True)
    assert r.status_code == 200, r.text
    assert r.json()["target_crop"] == duck and {g["crop"] for g in r.json()["grasps"]} == {duck}
    for target, msg in ((7, "no crop"), (True, "instance id"), ([1, 2], "world point")):
        r = _post(app_client, "/plan", {**body, "target": target}, binary=True)
        assert r.status_code == 422 and r.json()["field"] == "target", r.text
        assert msg in r.json()["detail"]
    cands = top_down_poses(np.random.default_rng(0), 4, center=centres[duck])
    rank = {**body, "method": "rank", "candidates": cands}
    r = _post(app_client, "/plan", {**rank, "crop": 0}, binary=True)
    assert r.status_code == 422 and r.json()["field"] == "target"
    # rank + target: candidates away from the target's crop are dropped, not scored against it
    far = top_down_poses(np.random.default_rng(1), 3, center=centres[(duck + 1) % 3])
    r = _post(app_client, "/plan", {**rank, "candidates": np.concatenate([cands, far]), "top_k": None}, binary=True)
    assert r.status_code == 200, r.text
    assert sorted(g["index"] for g in r.json()["grasps"]) == [0, 1, 2, 3]
    assert r.json()["dropped"].get("outside_crop") == 3


@pytest.mark.parametrize("change, field, words", [
    (lambda b: b.update(intrinsics=[[0, 0, 160], [0, 300, 120], [0, 0, 1]]), "intrinsics", "not invertible"),
    (lambda b: b.update(intrinsics=[[300, 0, 160], [0, 300, 120]]), "intrinsics", "3x3"),
    (lambda b: b["camera_pose"][0].__setitem__(0, 2.0), "camera_pose", "rigid"),
    (lambda b: b.update(mask=np.ones((10, 10), np.int32)), "mask", "differs"),
    (lambda b: b.update(depth=np.zeros((240, 320), np.float32)), "depth", "no valid pixel"),
    (lambda b: b.update(depth=np.full((240, 320), np.nan, np.float32)), "depth", "no valid pixel"),
    (lambda b: b.update(max_range=0.2), "depth", "max_range"),
    (lambda b: b.update(workspace=[5, 5, 5, 6, 6, 6]), "workspace", "inside the box"),
    (lambda b: b.update(workspace=[1, 1, 1, 0, 0, 0]), "workspace", "lo < hi"),
    (lambda b: b.update(depth=np.ones((240, 320), np.uint16)), "depth_scale", "required"),
    (lambda b: b.update(depth=np.ones(5)), "depth", "H x W"),
    (lambda b: b.pop("camera_pose"), "camera_pose", "required"),
    (lambda b: b.update(points=[[0, 0, 0]]), "depth", "not both"),
    (lambda b: b.update(labels=[1]), "labels", "mask"),
])
def test_bad_frames_are_422_naming_the_field(app_client, frame, change, field, words):
    data, mask, _ = frame
    body = _depth_body(data, mask)
    body["camera_pose"] = [list(r) for r in body["camera_pose"]]
    change(body)
    for binary in (True, False):
        r = _post(app_client, "/encode", body, binary)
        assert r.status_code == 422, r.text
        assert r.json()["field"] == field and words in r.json()["detail"], r.json()


def test_frame_fields_without_depth_and_points_limit(app_client, frame, tiny_weights):
    data, mask, labels = frame
    r = _post(app_client, "/encode", {"points": data.points, "intrinsics": data.K.tolist()}, binary=True)
    assert r.status_code == 422 and r.json()["field"] == "intrinsics"
    r = _post(app_client, "/plan", {"session_id": "x", **_depth_body(data, mask)}, binary=True)
    assert r.status_code == 422 and r.json()["field"] == "session_id"
    # a cloud clipped by a workspace box too
    box = [-0.05, -0.05, -0.1, 0.05, 0.05, 0.2]  # the first cube and the table round it
    r = _post(app_client, "/encode", {"points": data.points, "labels": labels, "workspace": box}, binary=True)
    assert r.status_code == 200, r.text
    kept = np.all((data.points >= box[:3]) & (data.points <= box[3:]), axis=1)
    assert r.json()["observation"]["points"] == int(kept.sum()) < len(data.points)
    centres = np.array([c["center"] for c in r.json()["crops"]])
    # the cube, and the piece of the duck inside the box; the second cube is gone
    assert len(centres) == 2 and np.all(np.abs(centres[:, :2]) <= 0.05)
    assert np.linalg.norm(centres[:, :2], axis=1).min() < 0.01
    with TestClient(create_app(small_settings(tiny_weights, max_points=5_000, max_body_mb=16.0))) as small:
        r = _post(small, "/encode", _depth_body(data, mask), binary=True)
        assert r.status_code == 422 and r.json()["field"] == "depth" and "workspace" in r.json()["detail"]
