"""Body limits, content types and malformed bodies: always a 4xx naming the problem, never a 5xx."""
from __future__ import annotations

import numpy as np

from clients import wire


def test_body_over_limit_by_content_length_is_413(client):
    big = b"{" + b" " * (4 * 2**20 + 10) + b"}"
    r = client.post("/encode", content=big, headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and r.json()["code"] == "payload_too_large" and r.json()["field"] == "body"


def test_body_over_limit_while_streaming_is_413(client):
    """No Content-Length (chunked): the limit is counted as the chunks arrive."""
    def chunks():
        for _ in range(80):
            yield b" " * 65536

    r = client.post("/encode", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and r.json()["code"] == "payload_too_large"


def test_unsupported_media_type_is_415(client):
    r = client.post("/encode", content=b"points=1", headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert r.status_code == 415 and r.json()["code"] == "unsupported_media_type"


def test_malformed_bodies_are_422(client):
    cases = [
        (b"{not json", "application/json", "body"),
        (b"[1, 2]", "application/json", "body"),
        (b"\xc1\xc1", wire.MSGPACK, "body"),
        (wire.pack({"points": {"dtype": "<f4", "shape": [2, 3], "data": b"\0" * 20}}), wire.MSGPACK, "points"),
        (wire.pack({"points": {"dtype": "<c8", "shape": [1, 3], "data": b"\0" * 24}}), wire.MSGPACK, "points"),
        (wire.pack({"points": {"dtype": "<f4", "shape": [-1, 3], "data": b""}}), wire.MSGPACK, "points"),
        (wire.pack({"points": "abc"}), wire.MSGPACK, "points"),
    ]
    for body, ctype, field in cases:
        r = client.post("/encode", content=body, headers={"Content-Type": ctype})
        assert r.status_code == 422, (body[:40], r.text)
        assert r.json()["field"] == field, r.json()


def test_inf_in_binary_points_is_422(client):
    pts = np.zeros((10, 3), np.float32)
    pts[7, 1] = np.inf
    r = client.post("/encode", content=wire.pack({"points": pts}), headers={"Content-Type": wire.MSGPACK})
    assert r.status_code == 422 and r.json()["field"] == "points" and "index 7" in r.json()["detail"]


def test_unknown_route_and_method(client):
    r = client.get("/nope")
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    r = client.get("/encode")
    assert r.status_code == 405 and r.json()["code"] == "method_not_allowed"


def test_wire_roundtrip_keeps_float32_bits():
    a = np.random.default_rng(0).normal(size=(5, 4, 4)).astype(np.float32)
    b = wire.unpack(wire.pack({"x": a, "n": [1, {"y": np.arange(3)}]}))
    assert b["x"].dtype == np.float32 and np.array_equal(a, b["x"])
    assert b["n"][1]["y"].tolist() == [0, 1, 2]
