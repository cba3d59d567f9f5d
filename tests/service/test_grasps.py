"""/score and /plan through the ASGI app: numbers equal the in-process evaluator's, bad input is 422."""
from __future__ import annotations

import json

import numpy as np
import pytest

from clients import wire
from model.pose import matrix_to_quat
from tests.service.helpers import NO_SCENE_TESTS, top_down_poses


def _score(client, body, binary=False):
    if binary:
        r = client.post("/score", content=wire.pack(body), headers={"Content-Type": wire.MSGPACK,
                                                                    "Accept": wire.MSGPACK})
        return r, (wire.unpack(r.content) if r.status_code == 200 else r.json())
    r = client.post("/score", content=json.dumps(wire_free(body), allow_nan=True),
                    headers={"Content-Type": "application/json"})
    return r, r.json()


def wire_free(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: wire_free(x) for k, x in v.items()}
    return v


@pytest.fixture(scope="module")
def poses():
    return top_down_poses(np.random.default_rng(5), 6, spread=0.02)


@pytest.fixture(scope="module")
def reference(client, cloud, poses):
    """What the in-process evaluator says for the same crops and poses (the service must agree)."""
    ev = client.app.state.worker.evaluator
    enc = ev.encode(cloud, np.array([[0, 0, 0], [0.02, 0, 0]], np.float32))
    return ev.score(enc, poses[:, :3, :3], poses[:, :3, 3])


def test_score_json_binary_and_quaternions_agree_with_in_process(client, session_id, poses, reference):
    r1, d1 = _score(client, {"session_id": session_id, "poses": poses})
    r2, d2 = _score(client, {"session_id": session_id, "poses": poses.astype(np.float32)}, binary=True)
    r3, d3 = _score(client, {"session_id": session_id, "positions": poses[:, :3, 3],
                             "quaternions": matrix_to_quat(poses[:, :3, :3])})
    assert r1.status_code == r2.status_code == r3.status_code == 200
    assert isinstance(d2["score"], np.ndarray) and d2["score"].dtype == np.float32
    for d in (d1, d2, d3):
        for k in ("quality", "collision", "score"):
            np.testing.assert_allclose(np.asarray(d[k]), getattr(reference, k), atol=2e-5)
    s = np.asarray(d1["score"])
    np.testing.assert_allclose(s, np.asarray(d1["quality"]) * (1 - np.asarray(d1["collision"])), atol=1e-6)
    assert d1["timings"]["batch_poses"] == 6


def test_score_crop_selection(client, session_id, poses):
    _, near = _score(client, {"session_id": session_id, "poses": poses})
    _, c0 = _score(client, {"session_id": session_id, "poses": poses, "crop": 0})
    _, c1 = _score(client, {"session_id": session_id, "poses": poses, "crop": 1})
    _, each = _score(client, {"session_id": session_id, "poses": poses, "crop": [0, 1, 0, 1, 0, 1]})
    # each pose's score follows the crop it was scored against
    expect = np.where(np.arange(6) % 2 == 0, c0["score"], c1["score"])
    np.testing.assert_allclose(each["score"], expect, atol=2e-5)
    assert not np.allclose(c0["score"], c1["score"], atol=1e-7)  # the crop matters
    nearest = np.linalg.norm(poses[:, None, :3, 3] - np.array([[0, 0, 0], [0.02, 0, 0]]), axis=2).argmin(1)
    np.testing.assert_allclose(near["score"], np.where(nearest == 0, c0["score"], c1["score"]), atol=2e-5)


def _bad_rot(poses):
    p = poses.copy()
    p[2, :3, :3] *= 1.1
    return p


def _nan(poses):
    p = poses.copy()
    p[4, 0, 3] = np.nan
    return p


@pytest.mark.parametrize(
    "make, field, needle",
    [
        (lambda P: {"poses": _bad_rot(P)}, "poses", "poses[2]"),
        (lambda P: {"poses": _nan(P)}, "poses", "poses[4]"),
        (lambda P: {"poses": P[:, :3]}, "poses", "(M, 4, 4)"),
        (lambda P: {"poses": P[:0]}, "poses", "at least one"),
        (lambda P: {"positions": P[:, :3, 3], "quaternions": np.zeros((6, 4))}, "quaternions", "quaternions[0]"),
        (lambda P: {"positions": P[:, :3, 3]}, "quaternions", "required"),
        (lambda P: {"positions": P[:2, :3, 3], "quaternions": [[0, 0, 0, 1]] * 3}, "quaternions", "rows"),
        (lambda P: {"poses": P, "positions": P[:, :3, 3], "quaternions": [[0, 0, 0, 1]] * 6}, "poses", "not both"),
        (lambda P: {}, "poses", "give poses"),
        (lambda P: {"poses": P, "crop": 2}, "crop", "out of range"),
        (lambda P: {"poses": P, "crop": [0, 0, 0, 0, 0, -1]}, "crop", "crop[5]"),
        (lambda P: {"poses": P, "crop": [0, 1]}, "crop", "2 indices for 6"),
        (lambda P: {"poses": P, "crop": 0.5}, "crop", "integer"),
        (lambda P: {"poses": P, "crop": True}, "crop", "integer"),
    ],
)
def test_score_invalid_is_422_naming_the_field(client, session_id, poses, make, field, needle):
    r, d = _score(client, {"session_id": session_id, **make(poses)})
    assert r.status_code == 422, d
    assert d["field"] == field and needle in d["detail"], d


def test_too_many_poses_is_422(client, session_id):
    P = np.tile(np.eye(4, dtype=np.float32), (20_001, 1, 1))
    r, d = _score(client, {"session_id": session_id, "poses": P}, binary=True)
    assert r.status_code == 422 and d["field"] == "poses" and "20001" in d["detail"]


def test_ten_thousand_poses_in_one_request(client, session_id):
    """The card asks for batches of at least 10,000 poses (here: accepted and answered in order)."""
    P = top_down_poses(np.random.default_rng(9), 10_000, spread=0.02).astype(np.float32)
    r, d = _score(client, {"session_id": session_id, "poses": P}, binary=True)
    assert r.status_code == 200
    assert d["score"].shape == (10_000,) and np.all((d["quality"] >= 0) & (d["quality"] <= 1))
    _, first = _score(client, {"session_id": session_id, "poses": P[:3]})
    np.testing.assert_allclose(d["score"][:3], first["score"], atol=2e-5)


def test_plan_cem_small(client, session_id):
    # the blob fixture is no graspable object: scene tests off, this checks CEM's mechanics
    body = {"session_id": session_id, "method": "cem", "top_k": 3, "seed": 1, "admissibility": NO_SCENE_TESTS,
            "cem": {"iterations": 2, "samples": 8, "seeds_per_crop": 16}}
    r = client.post("/plan", json=body)
    assert r.status_code == 200, r.text
    d = r.json()
    assert 1 <= len(d["grasps"]) <= 3 and d["evaluations"] <= 2 * (16 + 2 * 8)
    scores = [g["score"] for g in d["grasps"]]
    assert scores == sorted(scores, reverse=True)
    for g in d["grasps"]:
        T = np.asarray(g["matrix"])
        assert np.allclose(T[:3, 3], g["position"])
        assert np.allclose(matrix_to_quat(T[:3, :3])[0], g["quaternion"], atol=1e-6)
        z = T[:3, 2]
        assert np.degrees(np.arccos(np.clip(-z[2], -1, 1))) <= 45 + 1e-6  # approach constraint
    again = client.post("/plan", json=body).json()
    assert [g["score"] for g in again["grasps"]] == scores  # same seed -> same plan
    # early stop: a gain no sample can reach stops the crop after one round, so fewer evaluations
    lazy = client.post("/plan", json={**body, "cem": {**body["cem"], "stop_patience": 1, "stop_min_gain": 0.99}})
    assert lazy.status_code == 200, lazy.text
    assert lazy.json()["evaluations"] < d["evaluations"]
    # robust pick: the top candidates scored again under pose noise, so more evaluations
    robust = client.post("/plan", json={**body, "cem": {**body["cem"], "reselect_top": 4, "reselect_samples": 2}})
    assert robust.status_code == 200, robust.text
    assert d["evaluations"] < robust.json()["evaluations"] <= d["evaluations"] + 4 * 2 * len(d["crops"])


def test_plan_rank_matches_score(client, session_id, poses):
    r = client.post("/plan", json={"session_id": session_id, "method": "rank", "candidates": poses.tolist(),
                                   "admissibility": NO_SCENE_TESTS})
    assert r.status_code == 200, r.text
    d = r.json()
    _, s = _score(client, {"session_id": session_id, "poses": poses})
    assert [g["index"] for g in d["grasps"]] == list(np.argsort(-np.asarray(s["score"]), kind="stable"))
    assert [g["score"] for g in d["grasps"]] == pytest.approx(sorted(s["score"], reverse=True), abs=2e-5)


def test_plan_inline_observation_creates_a_session(client, cloud):
    r = client.post("/plan", json={"points": cloud.tolist(), "centers": [[0, 0, 0]], "method": "cem", "top_k": 1,
                                   "cem": {"iterations": 1, "samples": 4, "seeds_per_crop": 8}})
    assert r.status_code == 200, r.text
    sid = r.json()["session_id"]
    assert client.get(f"/sessions/{sid}").status_code == 200
    assert r.json()["crops"][0]["center"] == [0, 0, 0]


@pytest.mark.parametrize(
    "body, field",
    [
        ({"method": "cem"}, "session_id"),
        ({"method": "dance"}, "method"),
        ({"method": "cem", "cem": {"samples": 1}}, "cem.samples"),
        ({"method": "cem", "cem": {"seed_noise_deg": 120}}, "cem.seed_noise_deg"),
        ({"method": "cem", "cem": {"stop_patience": -1}}, "cem.stop_patience"),
        ({"method": "cem", "cem": {"stop_min_gain": 1.5}}, "cem.stop_min_gain"),
        ({"method": "cem", "cem": {"reselect_top": -1}}, "cem.reselect_top"),
        ({"method": "cem", "cem": {"reselect_samples": 0}}, "cem.reselect_samples"),
        ({"method": "cem", "cem": {"iterations": 100, "samples": 4096}}, "cem"),
        ({"method": "cem", "max_approach_deg": -1}, "max_approach_deg"),
        ({"method": "cem", "top_k": 0}, "top_k"),
        ({"method": "cem", "seed": -1}, "seed"),
        ({"method": "cem", "candidates": [np.eye(4).tolist()]}, "candidates"),
        ({"method": "rank", "candidates": [np.eye(4).tolist()], "crop": 7}, "crop"),
        ({"method": "cem", "admissibility": {"clearance_m": -0.01}}, "admissibility.clearance_m"),
        ({"method": "cem", "admissibility": {"max_hand_points": -1}}, "admissibility.max_hand_points"),
        ({"method": "cem", "admissibility": {"finger_margin_m": 0.05}}, "admissibility.finger_margin_m"),
        ({"method": "cem", "admissibility": {"min_closing_points": 1.5}}, "admissibility.min_closing_points"),
        ({"method": "cem", "admissibility": {"table": "maybe"}}, "admissibility.table"),
        ({"method": "cem", "admissibility": {"walls": True}}, "admissibility.walls"),
        ({"method": "cem", "sampler": "magic"}, "sampler"),
        ({"method": "cem", "plane": [0, 0, 1, 0]}, "plane"),
    ],
)
def test_plan_invalid_is_422(client, session_id, body, field):
    if body.get("method") != "cem" or "session_id" not in field:
        body = {"session_id": session_id, **body}
    r = client.post("/plan", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field, r.json()
