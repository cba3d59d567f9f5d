"""Issue 14 A-C: numbers too large for a float, ndarray shapes that overflow int64, and deep
nesting are 422s naming the field, never 500s (which also drop the client's keep-alive connection)."""
from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from clients import wire

HUGE = "1" + "0" * 400  # a JSON integer beyond float range


def _post_json_text(client, path: str, text: str):
    return client.post(path, content=text, headers={"Content-Type": "application/json"})


@pytest.mark.parametrize("field, value", [
    ("points", f"[[0, 0, 0], [{HUGE}, 0, 0]]"),
    ("centers", f"[[{HUGE}, 0, 0]]"),
    ("plane", f"[0, 0, 1, {HUGE}]"),
])
def test_huge_json_numbers_in_an_observation_are_422(client, cloud, field, value):
    points = json.dumps(cloud[:50].tolist())
    body = f'{{"points": {points if field != "points" else value}' + (f', "{field}": {value}' if field != "points" else "") + "}"
    r = _post_json_text(client, "/encode", body)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field, r.json()


@pytest.mark.parametrize("field, value", [
    ("poses", f"[[[1, 0, 0, {HUGE}], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]]"),
    ("positions", f"[[{HUGE}, 0, 0]]"),
    ("quaternions", f"[[0, 0, 0, {HUGE}]]"),
])
def test_huge_json_numbers_in_poses_are_422(client, session_id, field, value):
    extra = {"positions": ', "quaternions": [[0, 0, 0, 1]]', "quaternions": ', "positions": [[0, 0, 0]]'}.get(field, "")
    r = _post_json_text(client, "/score", f'{{"session_id": "{session_id}", "{field}": {value}{extra}}}')
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field


def test_huge_json_numbers_in_candidates_and_up_are_422(client, session_id):
    r = _post_json_text(client, "/plan", f'{{"session_id": "{session_id}", "method": "rank", "candidates": '
                                        f'[[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, {HUGE}], [0, 0, 0, 1]]]}}')
    assert r.status_code == 422 and r.json()["field"] == "candidates", r.text
    r = _post_json_text(client, "/plan", f'{{"session_id": "{session_id}", "up": [0, 0, {HUGE}]}}')
    assert r.status_code == 422 and r.json()["field"] == "up[2]", r.text  # pydantic names the element


def test_an_ndarray_shape_that_overflows_int64_is_422(client):
    # 2^32 x 2^32 x 3 wraps to 0 in int64 arithmetic; with empty data it used to reach reshape (500)
    nd = {"dtype": "<f4", "shape": [2**32, 2**32, 3], "data": b""}
    r = client.post("/encode", content=msgpack.packb({"points": nd}, use_bin_type=True),
                    headers={"Content-Type": wire.MSGPACK})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == "points"


@pytest.mark.parametrize("depth", [65, 500, 1000])
def test_deep_msgpack_nesting_is_422(client, depth):
    deep: object = 0
    for _ in range(depth):
        deep = [deep]
    r = client.post("/encode", content=msgpack.packb({"points": deep}, use_bin_type=True),
                    headers={"Content-Type": wire.MSGPACK})
    assert r.status_code == 422, r.text
    assert r.json()["code"] == "invalid_input"


def test_the_server_keeps_serving_after_bad_bodies(client, cloud):
    _post_json_text(client, "/encode", f'{{"points": [[{HUGE}, 0, 0]]}}')
    r = client.post("/encode", json={"points": cloud[:200].tolist(), "centers": [[0, 0, 0]]})
    assert r.status_code == 200


def test_wire_decodes_ordinary_nesting_and_refuses_deep_nesting():
    ok = wire.unpack(wire.pack({"poses": np.eye(4)[None].tolist()}))
    assert np.asarray(ok["poses"]).shape == (1, 4, 4)
    deep: object = 0
    for _ in range(wire.MAX_DEPTH + 2):
        deep = [deep]
    with pytest.raises(wire.WireError, match="nested deeper"):
        wire.unpack(msgpack.packb({"x": deep}))


# -- found by `make fuzz` (bench/reliability/fuzz.py) -------------------------------------------------
@pytest.mark.parametrize("binary", [False, True])
def test_finite_but_astronomic_coordinates_are_422_not_500(client, binary):
    # float32 points spanning ~1e38 m are finite, but Open3D's voxel grid raised "voxel_size is too
    # small" (RuntimeError -> 500) on them; coordinates beyond 1 km are now refused by name
    pts = np.zeros((40, 3), np.float32)
    pts[:, 0] = np.linspace(-3e38, 3e38, 40)
    if binary:
        r = client.post("/encode", content=wire.pack({"points": pts}), headers={"Content-Type": wire.MSGPACK})
    else:
        r = client.post("/encode", json={"points": pts.tolist()})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == "points" and "1000 m" in r.json()["detail"], r.json()


def test_coordinates_just_inside_the_bound_are_served(client, cloud):
    pts = cloud[:200] + np.float32(999.0)  # a cloud 1 km off the origin is still a valid cloud
    r = client.post("/encode", json={"points": pts.tolist(), "centers": [[999.0, 999.0, 999.0]]})
    assert r.status_code == 200, r.text


@pytest.mark.parametrize("field, body", [
    ("centers", {"centers": [[0, 0, 2e6]]}),
    ("plane", {"plane": [0, 0, 1, -5e4]}),
])
def test_astronomic_centres_and_plane_offsets_are_422(client, cloud, field, body):
    r = client.post("/encode", json={"points": cloud[:50].tolist(), **body})
    assert r.status_code == 422 and r.json()["field"] == field, r.text


@pytest.mark.parametrize("field, extra", [
    ("poses", {"poses": [[[1, 0, 0, 1e5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]]}),
    ("positions", {"positions": [[0, -1e9, 0]], "quaternions": [[0, 0, 0, 1]]}),
])
def test_astronomic_grasp_positions_are_422(client, session_id, field, extra):
    r = client.post("/score", json={"session_id": session_id, **extra})
    assert r.status_code == 422 and r.json()["field"] == field, r.text
