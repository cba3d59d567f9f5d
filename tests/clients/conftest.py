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


@pytest.fixture(scope="package")
def app_client(tiny_weights) -> TestClient:
    """The real app in-process; the SDK talks to it through the TestClient's transport."""
    settings = Settings(weights=tiny_weights, warmup=False, max_crops=4, max_body_mb=4)
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture(scope="package")
def cloud() -> np.ndarray:
    return blob(np.random.default_rng(0))
