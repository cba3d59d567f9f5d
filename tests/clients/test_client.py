"""The SDK against the in-process app (``transport=``): typed results, both transports, errors,
transparent re-encode, async twin."""
from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest

from clients import (AsyncGraspClient, GraspClient, InvalidInput, NoCrops, Plan, Scores, Session, SessionNotFound,
                     Unauthorized)
from model.pose import Pose, matrix_to_quat
from tests.service.helpers import NO_SCENE_TESTS, top_down_poses

POSES = top_down_poses(np.random.default_rng(3), 5, spread=0.02)


@pytest.fixture(params=[True, False], ids=["binary", "json"])
def sdk(request, app_client):
    with GraspClient("http://testserver", transport=app_client._transport, binary=request.param) as c:
        yield c


def test_encode_score_plan_typed(sdk, cloud):
    s = sdk.encode(cloud, centers=[[0, 0, 0], [0.02, 0, 0]])
    assert isinstance(s, Session) and s.n_crops == 2 and s.crop_source == "explicit"
    assert np.allclose(s.centers[1], [0.02, 0, 0])
    out = sdk.score(s, POSES)
    assert isinstance(out, Scores) and out.score.dtype == np.float32 and len(out) == 5
    via_quat = sdk.score(s, positions=POSES[:, :3, 3], quaternions=matrix_to_quat(POSES[:, :3, :3]))
    via_pose_objects = sdk.score(s, [Pose.from_matrix(T) for T in POSES])
    np.testing.assert_allclose(via_quat.score, out.score, atol=2e-5)
    np.testing.assert_allclose(via_pose_objects.score, out.score, atol=2e-5)
    plan = sdk.plan(s, method="rank", candidates=POSES, admissibility=NO_SCENE_TESTS)
    assert isinstance(plan, Plan) and plan.session is s
    assert [g.index for g in plan.grasps] == list(np.argsort(-out.score, kind="stable"))
    cem = sdk.plan(s, cem={"iterations": 1, "samples": 4, "seeds_per_crop": 8}, top_k=2,
                   admissibility=NO_SCENE_TESTS)
    assert 1 <= len(cem) <= 2 and cem.grasps[0].matrix.shape == (4, 4) and cem.evaluations > 0
    info = sdk.get_session(s)
    assert info.session_id == s.session_id and info.bytes > 0
    assert sdk.info().name == "tiny-test" and sdk.health() == {"status": "ok"} and sdk.ready()["ready"]
    assert "equigq_requests_total" in sdk.metrics()
    sdk.delete_session(s)


def test_same_numbers_over_both_transports(app_client, cloud):
    kw = dict(transport=app_client._transport)
    with GraspClient("http://testserver", binary=True, **kw) as b, GraspClient("http://testserver", binary=False, **kw) as j:
        sb, sj = b.encode(cloud, centers=[[0, 0, 0]]), j.encode(cloud, centers=[[0, 0, 0]])
        np.testing.assert_allclose(b.score(sb, POSES).score, j.score(sj, POSES).score, atol=1e-6)


def test_reencode_after_session_loss(sdk, cloud):
    s = sdk.encode(cloud, centers=[[0, 0, 0]])
    before = sdk.score(s, POSES)
    first_id = s.session_id
    sdk.delete_session(s)  # what TTL expiry or eviction does, from the client's point of view
    after = sdk.score(s, POSES)
    assert s.reencodes == 1 and s.session_id != first_id
    np.testing.assert_allclose(after.score, before.score, atol=1e-6)
    sdk.delete_session(s)
    plan = sdk.plan(s, method="rank", candidates=POSES, admissibility=NO_SCENE_TESTS)  # /plan re-encodes too
    assert s.reencodes == 2 and plan.session is s
    with pytest.raises(SessionNotFound):  # a bare id carries no cloud: nothing to re-encode
        sdk.score(first_id, POSES)


def test_reencode_can_be_switched_off(app_client, cloud):
    with GraspClient("http://testserver", transport=app_client._transport, reencode=False) as c:
        s = c.encode(cloud, centers=[[0, 0, 0]])
        c.delete_session(s)
        with pytest.raises(SessionNotFound) as e:
            c.score(s, POSES)
    assert e.value.status_code == 404 and e.value.response is not None and e.value.field == "session_id"


def test_errors_are_typed(sdk, cloud):
    s = sdk.encode(cloud, centers=[[0, 0, 0]])
    bad = POSES.copy()
    bad[1, :3, :3] *= 2
    with pytest.raises(InvalidInput) as e:
        sdk.score(s, bad)
    assert e.value.field == "poses" and "poses[1]" in e.value.detail and e.value.status_code == 422
    with pytest.raises(InvalidInput):
        sdk.score(s, POSES, crop=3)
    rng = np.random.default_rng(0)
    with pytest.raises(NoCrops):
        sdk.encode(np.c_[rng.uniform(-0.2, 0.2, (500, 2)), np.zeros(500)])


def test_plan_inline_returns_a_reusable_session(sdk, cloud):
    plan = sdk.plan(points=cloud, centers=[[0, 0, 0]], cem={"iterations": 1, "samples": 4, "seeds_per_crop": 8},
                    top_k=1)
    s = plan.session
    assert isinstance(s, Session) and s.n_crops == 1
    sdk.delete_session(s)
    sdk.score(s, POSES)  # the inline cloud was kept: re-encode works for it too
    assert s.reencodes == 1


def test_async_client_same_api(app_client, cloud):
    app = app_client.app

    async def main():
        async with AsyncGraspClient("http://testserver", transport=httpx.ASGITransport(app=app)) as c:
            s = await c.encode(cloud, centers=[[0, 0, 0]])
            outs = await asyncio.gather(*(c.score(s, POSES) for _ in range(3)))
            await c.delete_session(s)
            again = await c.score(s, POSES)
            info = await c.info()
            plan = await c.plan(s, method="rank", candidates=POSES, admissibility=NO_SCENE_TESTS)
            return outs, again, s, info, plan

    outs, again, s, info, plan = asyncio.run(main())
    for o in outs[1:]:
        np.testing.assert_allclose(o.score, outs[0].score, atol=1e-6)
    np.testing.assert_allclose(again.score, outs[0].score, atol=1e-6)
    assert s.reencodes == 1 and info.name == "tiny-test" and len(plan) == len(POSES)


def test_unauthorized_is_typed(tiny_weights):
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    app = create_app(Settings(weights=tiny_weights, warmup=False, api_keys="right-key-1234"))
    with TestClient(app) as tc:
        with GraspClient("http://testserver", transport=tc._transport, api_key="wrong-key-1234") as c:
            with pytest.raises(Unauthorized):
                c.info()
        with GraspClient("http://testserver", transport=tc._transport, api_key="right-key-1234") as c:
            assert c.info().auth is True


def test_connection_errors_are_retried_then_raised():
    from clients import ConnectionFailed
    from tests.service.helpers import free_port

    import time

    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    t0 = time.perf_counter()
    with GraspClient(url, max_retries=2, backoff_s=0.1) as c:
        with pytest.raises(ConnectionFailed) as e:
            c.health()
    # two back-offs of at least half their nominal 0.1 s and 0.2 s happened before giving up
    assert time.perf_counter() - t0 >= 0.15 and "3 attempt(s)" in str(e.value)


def test_errors_carry_the_request_id(sdk):
    with pytest.raises(SessionNotFound) as e:
        sdk.score("no-such-session", POSES)
    assert e.value.request_id and e.value.request_id in str(e.value)
