"""In-process app fixtures (TestClient runs the real lifespan: weights load, warm-up, drain)."""
from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.main import create_app
from service.settings import Settings
from tests.service.helpers import blob


def small_settings(**kw) -> Settings:
    """Test limits small enough to hit; the model is the real default (seeded random init)."""
    base = dict(warmup=False, max_body_mb=4.0, max_points=20_000, max_crops=4, session_ttl_s=600)
    return Settings(**{**base, **kw})


@pytest.fixture(scope="package")
def client() -> TestClient:
    with TestClient(create_app(small_settings())) as c:
        yield c


@pytest.fixture(scope="package")
def cloud() -> np.ndarray:
    return blob(np.random.default_rng(0))


@pytest.fixture(scope="package")
def session_id(client: TestClient, cloud: np.ndarray) -> str:
    r = client.post("/encode", json={"points": cloud.tolist(), "centers": [[0, 0, 0], [0.02, 0, 0]]})
    assert r.status_code == 200, r.text
    return r.json()["session_id"]
