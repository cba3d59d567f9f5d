"""/encode and /sessions/{id} through the ASGI app (real model, real planners crop finder)."""
from __future__ import annotations

import numpy as np
import pytest

from clients import wire
from tests.service.helpers import blob, box_on_table


def test_encode_explicit_centers(client, cloud):
    r = client.post("/encode", json={"points": cloud.tolist(), "centers": [[0, 0, 0], [0.02, 0, 0]]})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["crop_source"] == "explicit"
    assert [c["index"] for c in d["crops"]] == [0, 1]
    assert d["crops"][1]["center"] == pytest.approx([0.02, 0, 0])
    inside = int((np.linalg.norm(cloud, axis=1) <= 0.1).sum())
    assert d["crops"][0]["n_points"] == inside
    assert 0 < d["expires_in_s"] <= 600
    assert d["timings"]["encode_ms"] > 0 and d["timings"]["total_ms"] >= d["timings"]["compute_ms"]


def test_encode_clusters_finds_the_box(client):
    pts = box_on_table(np.random.default_rng(1), center=(0.05, -0.02))
    r = client.post("/encode", json={"points": pts.tolist()})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["crop_source"] == "clusters" and len(d["crops"]) == 1
    assert np.allclose(d["crops"][0]["center"][:2], [0.05, -0.02], atol=0.01)


def test_encode_labels(client):
    rng = np.random.default_rng(2)
    pts = np.vstack([blob(rng, 400, (0, 0, 0), 0.01), blob(rng, 400, (0.3, 0, 0), 0.01)])
    labels = [0] * 400 + [1] * 400
    r = client.post("/encode", json={"points": pts.tolist(), "labels": labels})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["crop_source"] == "labels" and len(d["crops"]) == 2
    xs = sorted(c["center"][0] for c in d["crops"])
    assert xs == pytest.approx([0, 0.3], abs=0.005)


def test_encode_binary_matches_json(client, cloud):
    body = {"points": wire.encode_array(cloud), "centers": wire.encode_array(np.zeros((1, 3)))}
    r = client.post("/encode", content=wire.pack(body),
                    headers={"Content-Type": wire.MSGPACK, "Accept": wire.MSGPACK})
    assert r.status_code == 200 and r.headers["content-type"] == wire.MSGPACK
    d = wire.unpack(r.content)
    assert d["crops"][0]["n_points"] == int((np.linalg.norm(cloud, axis=1) <= 0.1).sum())


def test_get_and_delete_session(client, cloud):
    sid = client.post("/encode", json={"points": cloud.tolist(), "centers": [[0, 0, 0]]}).json()["session_id"]
    r = client.get(f"/sessions/{sid}")
    assert r.status_code == 200
    d = r.json()
    n_points = client.app.state.worker.evaluator.n_points
    assert d["session_id"] == sid and d["bytes"] >= n_points * 3 * 4 and d["up"] == [0, 0, 1]
    assert client.delete(f"/sessions/{sid}").status_code == 204
    for r in (client.get(f"/sessions/{sid}"), client.delete(f"/sessions/{sid}"),
              client.post("/score", json={"session_id": sid, "poses": np.eye(4)[None].tolist()})):
        assert r.status_code == 404 and r.json()["code"] == "session_not_found"
        assert r.json()["field"] == "session_id"


@pytest.mark.parametrize(
    "body, field",
    [
        ({"points": [[0, 0, float("nan")]]}, "points"),
        ({"points": [[0, 0]]}, "points"),
        ({"points": []}, "points"),
        ({"points": [[0, 0, 0], [1, 2]]}, "points"),
        ({"points": [[0, 0, 0]], "labels": [1, 2]}, "labels"),
        ({"points": [[0, 0, 0]], "labels": [0.5]}, "labels"),
        ({"points": [[0, 0, 0]], "up": [0, 0, 0]}, "up"),
        ({"points": [[0, 0, 0]], "crop_radius": 0.2}, "crop_radius"),
        ({"points": [[0, 0, 0]], "centers": [[0, 0, 0]] * 5}, "centers"),
        ({"points": [[0, 0, 0]], "max_crops": 99}, "max_crops"),
        ({"points": [[0, 0, 0]], "bogus": 1}, "bogus"),
        ({}, "points"),
    ],
)
def test_encode_invalid_is_422_naming_the_field(client, body, field):
    r = client.post("/encode", content=__import__("json").dumps(body, allow_nan=True),
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    d = r.json()
    assert d["code"] == "invalid_input" and d["field"] == field, d
    assert field in d["detail"]


def test_too_many_points_is_422(client):
    pts = np.zeros((20_001, 3), np.float32)
    r = client.post("/encode", content=wire.pack({"points": pts}), headers={"Content-Type": wire.MSGPACK})
    assert r.status_code == 422 and r.json()["field"] == "points" and "20001" in r.json()["detail"]


def test_no_crops_is_422(client):
    rng = np.random.default_rng(3)
    table_only = np.c_[rng.uniform(-0.2, 0.2, (800, 2)), np.zeros(800)]
    r = client.post("/encode", json={"points": table_only.tolist()})
    assert r.status_code == 422
    d = r.json()
    assert d["code"] == "no_crops" and d["field"] == "points" and "no crop" in d["detail"]


def test_explicit_center_without_points_is_422(client, cloud):
    r = client.post("/encode", json={"points": cloud.tolist(), "centers": [[0, 0, 0], [5.0, 5.0, 5.0]]})
    assert r.status_code == 422
    assert r.json()["field"] == "centers" and "centers[1]" in r.json()["detail"]
