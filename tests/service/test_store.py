"""SessionStore: LRU by bytes, idle TTL (injected clock), 404 semantics."""
from __future__ import annotations

import numpy as np
import pytest

from service.errors import PayloadTooLarge, SessionNotFound
from service.sessions import Session, SessionStore


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _session(nbytes: int) -> Session:
    return Session(encoded=None, centers=np.zeros((1, 3), np.float32), n_raw=np.ones(1), crop_source="explicit",
                   up=np.array([0, 0, 1.0]), weights_id="w", nbytes=nbytes)


def test_lru_eviction_by_bytes():
    store = SessionStore(budget_bytes=300, ttl_s=60, clock=Clock())
    a, b, c = _session(100), _session(100), _session(100)
    for s in (a, b, c):
        store.add(s)
    store.get(a.id)  # a becomes most recently used; b is now the oldest
    evicted = store.add(_session(150))
    assert evicted == [b.id, c.id] and store.bytes_held == 250 and len(store) == 2
    with pytest.raises(SessionNotFound):
        store.get(b.id)
    assert store.get(a.id) is a and store.evicted == 2


def test_idle_ttl_expiry_and_refresh():
    clock = Clock()
    store = SessionStore(budget_bytes=10_000, ttl_s=10, clock=clock)
    a, b = _session(10), _session(10)
    store.add(a)
    store.add(b)
    clock.t += 8
    store.get(a.id)  # touching refreshes the TTL
    assert store.expires_in(a) == pytest.approx(10) and store.expires_in(b) == pytest.approx(2)
    clock.t += 5
    with pytest.raises(SessionNotFound) as e:
        store.get(b.id)
    assert e.value.code == "session_not_found" and e.value.field == "session_id"
    assert store.get(a.id) is a
    clock.t += 11
    assert store.sweep() == 1 and len(store) == 0 and store.bytes_held == 0 and store.expired == 2


def test_session_larger_than_budget_is_413():
    store = SessionStore(budget_bytes=100, ttl_s=10, clock=Clock())
    with pytest.raises(PayloadTooLarge):
        store.add(_session(101))
    assert len(store) == 0


def test_delete():
    store = SessionStore(budget_bytes=100, ttl_s=10, clock=Clock())
    s = _session(10)
    store.add(s)
    store.delete(s.id)
    assert store.bytes_held == 0
    with pytest.raises(SessionNotFound):
        store.delete(s.id)


def test_eviction_through_the_app(tiny_weights, cloud, client, session_id):
    """A budget for ~2 sessions: the third upload evicts the least recently used one (404 after)."""
    from fastapi.testclient import TestClient

    from service.main import create_app
    from tests.service.conftest import small_settings

    # a one-crop session of the same cloud: its crop plus the observed scene
    one = client.post("/encode", json={"points": cloud.tolist(), "centers": [[0, 0, 0]]}).json()["session_id"]
    size = client.get(f"/sessions/{one}").json()["bytes"]
    two = client.get(f"/sessions/{session_id}").json()["bytes"]
    assert 0 < two - size < size  # the second crop adds its bytes, the scene is counted once
    with TestClient(create_app(small_settings(tiny_weights, session_budget_mb=2.5 * size / 2**20))) as c:
        body = {"points": cloud.tolist(), "centers": [[0, 0, 0]]}
        first = c.post("/encode", json=body).json()
        assert c.get(f"/sessions/{first['session_id']}").json()["bytes"] == size
        second = c.post("/encode", json=body).json()
        c.get(f"/sessions/{first['session_id']}")  # first is now the most recently used
        c.post("/encode", json=body)
        assert c.get(f"/sessions/{second['session_id']}").status_code == 404
        assert c.get(f"/sessions/{first['session_id']}").status_code == 200
        assert "equigq_session_evictions 1.0" in c.get("/metrics").text
