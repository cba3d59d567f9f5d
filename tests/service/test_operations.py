"""/health, /ready, /info, /metrics, OpenAPI, auth — in-process."""
from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from clients import wire
from service.main import create_app
from tests.service.conftest import small_settings


def test_health_ready_info(client, tiny_weights):
    assert client.get("/health").json() == {"status": "ok"}
    r = client.get("/ready")
    assert r.status_code == 200 and r.json()["ready"] is True and r.json()["random_init"] is False
    info = client.get("/info").json()
    assert info["name"] == "tiny-test" and info["random_init"] is False and info["warning"] is None
    assert info["gripper"]["max_opening_m"] == 0.08 and info["gripper"]["quaternion_order"] == "xyzw"
    g = info["gripper"]
    # hand geometry in numbers (issue 16): TCP -> hand link 0.0584 + 0.0538 m, fingers 5 cm deep
    assert g["tcp_to_flange_m"] == 0.1122 and g["finger_depth_m"] == 0.05 and g["pre_grasp_distance_m"] == 0.05
    T = np.asarray(g["T_grasp_hand_link"])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    assert T[2, 3] == -0.1122 and g["boxes"]["closing_region"]["lo"][2] == -0.05
    assert info["limits"]["max_points"] == 20_000 and info["limits"]["max_poses"] >= 10_000
    assert info["crop_radius"] == 0.1 and info["transports"]["binary"] == wire.MSGPACK
    assert info["config"]["n_points"] == 64 and info["auth"] is False


def test_metrics_count_requests_batches_and_sessions(client, session_id):
    client.post("/score", json={"session_id": session_id, "poses": [np.eye(4).tolist()]})
    text = client.get("/metrics").text
    assert 'equigq_requests_total{method="POST",route="/score",status="200"}' in text
    assert 'route="/sessions/{session_id}"' in text or "/sessions/" not in text  # templates, never raw ids
    assert session_id not in text
    for name in ("equigq_request_seconds_bucket", "equigq_queue_wait_seconds_bucket", "equigq_batch_requests_bucket",
                 "equigq_batch_poses_bucket", "equigq_sessions ", "equigq_session_bytes ", "equigq_queue_depth "):
        assert name in text, name
    sessions = float(text.split("\nequigq_sessions ")[1].split()[0])
    assert sessions >= 1


def test_openapi_documents_both_transports_and_error_codes(client):
    spec = client.get("/openapi.json").json()
    body = spec["paths"]["/score"]["post"]["requestBody"]["content"]
    assert set(body) == {"application/json", wire.MSGPACK}
    assert "ScoreRequest" in spec["components"]["schemas"]
    assert spec["components"]["schemas"]["ScoreRequest"]["properties"]["poses"]["description"].startswith("(M, 4, 4)")
    assert {"404", "422", "503"} <= set(spec["paths"]["/score"]["post"]["responses"])
    ops = {op["operationId"] for p in spec["paths"].values() for op in p.values()}
    assert ops == {"encode", "get_session", "delete_session", "score", "plan", "health", "ready", "info", "metrics",
                   "view_token", "view_session"}


def test_error_answers_of_the_html_viewer_are_documented_as_json(client):
    """The viewer route answers HTML, its errors JSON: the spec must say so (schemathesis' content-type
    check failed on it), and the 404 it documents is what it sends."""
    spec = client.get("/openapi.json").json()
    responses = spec["paths"]["/sessions/{session_id}/view"]["get"]["responses"]
    assert list(responses["200"]["content"]) == ["text/html"]
    for code in ("401", "404", "422"):
        assert list(responses[code]["content"]) == ["application/json"], code
    r = client.get("/sessions/nope/view")
    assert r.status_code == 404 and r.headers["content-type"].startswith("application/json")
    assert r.json()["code"] == "session_not_found"


def test_default_model_serves_the_shipped_weights():
    """No checkpoint configured -> the shipped default (model/weights/equigqnet.pt) when it exists,
    never silently a random init."""
    from model.evaluator import WEIGHTS_DIR

    with TestClient(create_app(small_settings(None))) as c:
        ready = c.get("/ready").json()
        info = c.get("/info").json()
    assert info["name"] == "equigqnet"
    if (WEIGHTS_DIR / "equigqnet.pt").exists():
        assert ready["random_init"] is False and info["random_init"] is False
        assert "random-init" not in ready["detail"] and len(info["weights_id"]) == 12
    else:
        assert ready["random_init"] is True and "random-init" in ready["detail"]


def test_a_model_without_weights_announces_random_init():
    """A config with no shipped checkpoint -> a seeded random init, said loudly everywhere."""
    with TestClient(create_app(small_settings(None, model_name="h_rotmaf_dgcnn"))) as c:
        ready = c.get("/ready").json()
        info = c.get("/info").json()
    assert "random-init" in ready["detail"] and ready["random_init"] is True
    assert info["random_init"] is True and "meaningless" in info["warning"] and info["name"] == "h_rotmaf_dgcnn"


@pytest.fixture(scope="module")
def auth_client(tiny_weights):
    with TestClient(create_app(small_settings(tiny_weights, api_keys="first-key-123,second-key-456"))) as c:
        yield c


def test_auth_on(auth_client):
    c = auth_client
    for method, path in [("post", "/encode"), ("post", "/score"), ("post", "/plan"), ("get", "/sessions/x"),
                         ("delete", "/sessions/x"), ("get", "/info"), ("get", "/metrics")]:
        r = getattr(c, method)(path)
        assert r.status_code == 401 and r.json()["code"] == "unauthorized", (path, r.text)
        r = getattr(c, method)(path, headers={"X-API-Key": "wrong-key-000"})
        assert r.status_code == 401 and "not accepted" in r.json()["detail"]
    assert c.get("/health").status_code == 200 and c.get("/ready").status_code == 200  # probes stay open
    for key in ("first-key-123", "second-key-456"):
        assert c.get("/info", headers={"X-API-Key": key}).json()["auth"] is True
    r = c.get("/sessions/x", headers={"X-API-Key": "second-key-456"})
    assert r.status_code == 404  # authenticated, then the real answer


def test_auth_off_needs_no_key(client):
    assert client.get("/info").status_code == 200


def test_request_id_is_echoed_or_generated(client):
    r = client.get("/health", headers={"X-Request-ID": "cell-7.pick-0042"})
    assert r.headers["x-request-id"] == "cell-7.pick-0042"
    generated = client.get("/health").headers["x-request-id"]
    assert len(generated) == 32 and generated != client.get("/health").headers["x-request-id"]
    assert client.get("/health", headers={"X-Request-ID": "bad id\\n"}).headers["x-request-id"] != "bad id\\n"
    r = client.post("/score", json={"session_id": "nope", "poses": [np.eye(4).tolist()]})
    assert r.status_code == 404 and r.headers["x-request-id"]
