"""In-process app fixtures (TestClient runs the real lifespan: weights load, warm-up, drain)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.main import create_app
from service.settings import Settings
from tests.service.helpers import blob, tiny_checkpoint


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory) -> Path:
    return tiny_checkpoint(tmp_path_factory.getbasetemp() / "tiny-test.pt")


def small_settings(weights: Path | None, **kw) -> Settings:
    """Test limits small enough to hit, and the shrunk checkpoint (None: the default model)."""
    base = dict(weights=weights, warmup=False, max_body_mb=4.0, max_points=20_000, max_crops=4, session_ttl_s=600)
    return Settings(**{**base, **kw})


@pytest.fixture(scope="package")
def client(tiny_weights) -> TestClient:
    with TestClient(create_app(small_settings(tiny_weights))) as c:
        yield c


@pytest.fixture(scope="package")
def cloud() -> np.ndarray:
    return blob(np.random.default_rng(0))


@pytest.fixture(scope="package")
def session_id(client: TestClient, cloud: np.ndarray) -> str:
    r = client.post("/encode", json={"points": cloud.tolist(), "centers": [[0, 0, 0], [0.02, 0, 0]]})
    assert r.status_code == 200, r.text
    return r.json()["session_id"]
