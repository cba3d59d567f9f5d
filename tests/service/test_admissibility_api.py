"""The planner's scene tests through the HTTP API: plane in, reasons out, switches, 422s."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tests.service.helpers import NO_SCENE_TESTS, box_on_table, top_down_poses


@pytest.fixture(scope="module")
def table_box() -> np.ndarray:
    return box_on_table(np.random.default_rng(3), n_table=3000, n_box=1500)


def _encode(client, **body):
    r = client.post("/encode", json={k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in body.items()})
    assert r.status_code == 200, r.text
    sid = r.json()["session_id"]
    return sid, client.get(f"/sessions/{sid}").json()


def test_the_support_plane_is_given_fitted_or_the_lowest_point(client, table_box, cloud):
    _, s = _encode(client, points=table_box)  # the table is in this cloud
    assert s["plane_source"] == "fitted"
    np.testing.assert_allclose(s["plane"], [0, 0, 1, 0], atol=0.01)
    _, s = _encode(client, points=table_box, plane=[0, 0, 2, 0.02])  # given wins, normalised
    assert s["plane_source"] == "given" and s["plane"] == pytest.approx([0, 0, 1, 0.01])
    _, s = _encode(client, points=cloud, centers=[[0, 0, 0]])  # a blob: no table to fit
    assert s["plane_source"] == "lowest_point"
    assert s["plane"][3] == pytest.approx(float(cloud[:, 2].min()), abs=1e-6)
    assert 0 < s["scene_points"] <= len(cloud)


def _assert_422_naming(client, cloud, field: str, raw: str) -> None:
    """/encode and inline /plan of a cloud with ``field`` set to the raw JSON ``raw``: 422 naming it."""
    points = json.dumps(cloud[:100].tolist())
    for path in ("/encode", "/plan"):
        r = client.post(path, content=f'{{"points": {points}, "{field}": {raw}}}',
                        headers={"Content-Type": "application/json"})
        assert r.status_code == 422, (path, raw, r.text)
        assert r.json()["field"] == field, r.json()


@pytest.mark.parametrize("plane", ["[0, 0, 0, 1]", "[0, 0, 1]", "[0, 0, 1, 0, 0]", "[0, 0, -1, 0]", "[1, 0, 0, 0]",
                                   '["a", 0, 1, 0]', "[0, 0, 1e400, 0]", "[0, 0, 1, 1e400]", "5"])
def test_bad_planes_are_422_naming_the_field(client, cloud, plane):
    _assert_422_naming(client, cloud, "plane", plane)


def test_plan_reports_what_was_dropped_and_keeps_only_admissible_grasps(client, table_box):
    sid, _ = _encode(client, points=table_box, plane=[0, 0, 1, 0])
    body = {"session_id": sid, "method": "cem", "top_k": 5, "seed": 0,
            "cem": {"iterations": 2, "samples": 32, "seeds_per_crop": 64}}
    r = client.post("/plan", json=body)
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["plane_source"] == "given" and d["seeds"]["sampler"] == "image_antipodal"
    assert d["seeds"]["antipodal_pairs"][0] > 0 and d["seeds"]["admissible_seeds"][0] > 0
    assert set(d["dropped"]) <= {"tilt", "outside_crop", "table", "collision_points", "unseen", "empty",
                                 "two_objects"}
    assert sum(d["dropped"].values()) + d["evaluations"] == d["candidates"]
    assert d["grasps"], d["reason"]
    poses = np.asarray([g["matrix"] for g in d["grasps"]])
    s = client.post("/score", json={"session_id": sid, "poses": poses.tolist(), "admissibility": {}}).json()
    assert all(s["admissible"]) and s["rejected_by"] == [None] * len(poses)
    for g in d["grasps"]:  # fingertips above the table by the clearance, on a 5 cm box
        assert g["position"][2] > 0.005 and g["position"][2] < 0.05


def test_switching_the_tests_off_is_the_papers_planner(client, table_box):
    sid, _ = _encode(client, points=table_box, plane=[0, 0, 1, 0])
    body = {"session_id": sid, "method": "cem", "top_k": 5, "seed": 0, "sampler": "normal_pairs",
            "admissibility": NO_SCENE_TESTS, "cem": {"iterations": 1, "samples": 16, "seeds_per_crop": 32}}
    d = client.post("/plan", json=body).json()
    assert not set(d["dropped"]) & {"table", "collision_points", "unseen", "empty", "two_objects"}
    assert d["seeds"]["sampler"] == "normal_pairs"


def test_score_flags_poses_when_asked_and_stays_a_model_call(client, table_box):
    sid, _ = _encode(client, points=table_box, plane=[0, 0, 1, 0])
    P = top_down_poses(np.random.default_rng(1), 3, center=(0.0, 0.0, 0.03))
    P[1, 2, 3] = -0.01  # into the table
    P[2, :2, 3] = (0.2, 0.2)  # over bare table: nothing between the fingers
    plain = client.post("/score", json={"session_id": sid, "poses": P.tolist()}).json()
    assert "admissible" not in plain or plain["admissible"] is None
    flagged = client.post("/score", json={"session_id": sid, "poses": P.tolist(),
                                          "admissibility": {"min_closing_points": 3}}).json()
    assert flagged["score"] == pytest.approx(plain["score"], abs=1e-6)  # the scores are the model's either way
    assert flagged["admissible"][1:] == [False, False]
    assert flagged["rejected_by"][1:] == ["table", "empty"]
    off = client.post("/score", json={"session_id": sid, "poses": P.tolist(),
                                      "admissibility": {"table": False, "free_space": False}}).json()
    assert off["admissible"] == [True, True, True]


def _one_view(cloud: np.ndarray, eye) -> np.ndarray:
    """The table and the box faces a camera at ``eye`` sees (box_on_table's 4 x 6 x 5 cm box)."""
    box = cloud[:, 2] > 1e-6
    n = np.zeros_like(cloud)
    top = box & np.isclose(cloud[:, 2], 0.05)
    n[top] = (0, 0, 1)
    for axis, half in ((0, 0.02), (1, 0.03)):
        face = box & ~top & np.isclose(np.abs(cloud[:, axis]), half)
        n[face, axis] = np.sign(cloud[face, axis])
    return cloud[~box | (np.einsum("ij,ij->i", n, np.asarray(eye) - cloud) > 0)]


def test_a_viewpoint_keeps_the_fingers_out_of_what_the_camera_did_not_see(client, table_box):
    eye = [0.5, 0.0, 0.15]  # low on the box's +x side
    seen = _one_view(table_box, eye)
    poses = top_down_poses(np.random.default_rng(0), 2, center=(0.0, 0.0, 0.03), spread=0.0)
    poses[:, :3, :3] = [[[1, 0, 0], [0, -1, 0], [0, 0, -1]], [[0, 1, 0], [1, 0, 0], [0, 0, -1]]]  # close along x, y
    flags = {}
    for name, vp in (("with", eye), ("without", None)):
        sid, _ = _encode(client, points=seen, plane=[0, 0, 1, 0], **({"viewpoint": vp} if vp else {}))
        flags[name] = client.post("/score", json={"session_id": sid, "poses": poses.tolist(),
                                                  "admissibility": {}}).json()["rejected_by"]
        plan = client.post("/plan", json={"session_id": sid, "method": "cem", "seed": 0, "top_k": 3,
                                          "cem": {"iterations": 2, "samples": 32, "seeds_per_crop": 64}}).json()
        flags[name + "_plan"] = plan
        # ranking the given candidates once answered 500 when the unseen test dropped one (RESULTS Y)
        r = client.post("/plan", json={"session_id": sid, "method": "rank", "candidates": poses.tolist()})
        assert r.status_code == 200, r.text
        flags[name + "_rank"] = r.json()
    # the x-closing finger behind the -x face is in space the camera could not see; along y it is not
    assert flags["with"] == ["unseen", None] and flags["without"] == [None, None]
    assert flags["with_rank"]["dropped"] == {"unseen": 1} and [g["index"] for g in flags["with_rank"]["grasps"]] == [1]
    assert "where the camera could not see" in flags["with_rank"]["reason"]
    assert len(flags["without_rank"]["grasps"]) == 2
    assert flags["with_plan"]["dropped"]["unseen"] > 0 and flags["with_plan"]["grasps"]
    assert flags["without_plan"]["dropped"].get("unseen", 0) == 0


@pytest.mark.parametrize("vp", ["[0, 0]", "[0, 0, 1e400]", '["a", 0, 1]', "5"])
def test_bad_viewpoints_are_422_naming_the_field(client, cloud, vp):
    _assert_422_naming(client, cloud, "viewpoint", vp)


def test_the_shared_store_keeps_the_viewpoint(table_box):
    """A session read back from Redis (service.stores) plans with the same unseen test."""
    import torch

    from model.evaluator import EncodedCrops
    from planners import observe_scene
    from service.sessions import Session
    from service.stores import dumps, loads

    sc = observe_scene(table_box, plane=[0, 0, 1, 0], viewpoint=[0.5, 0.0, 0.15])
    enc = EncodedCrops(centers=np.zeros((1, 3), np.float32), points=np.zeros((1, 8, 3), np.float32),
                       n_raw=np.ones(1, np.int64), features=[torch.zeros(1, 2, 3)], config_name="x", encode_s=0.0)
    s = Session(encoded=enc, centers=np.zeros((1, 3), np.float32), n_raw=np.ones(1), crop_source="explicit",
                up=np.array([0.0, 0, 1]), weights_id="w", nbytes=1, scene=sc)
    back = loads(dumps(s)).scene
    np.testing.assert_array_equal(back.viewpoint, [0.5, 0.0, 0.15])
    P = top_down_poses(np.random.default_rng(0), 1, center=(0.0, 0.0, 0.03), spread=0.0)
    from planners.admissibility import unseen_fraction

    assert unseen_fraction(P[:, :3, :3], P[:, :3, 3], back) == pytest.approx(unseen_fraction(P[:, :3, :3], P[:, :3, 3], sc))
