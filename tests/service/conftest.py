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
    """Test limits small enough to hit, and the shrunk checkpoint (None: the default model). fp32:
    ``auto`` decides by timing on this CPU, and tests that compare scores need one precision
    (test_precision.py tests ``auto``)."""
    base = dict(weights=weights, warmup=False, max_body_mb=4.0, max_points=20_000, max_crops=4, session_ttl_s=600,
                precision="fp32")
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


#: two cubes and a duck, not touching, at fixed poses (no physics: rendering only)
_OBJECTS = (("cube_small", (0.0, 0.0, 0.025)), ("cube_small", (0.09, 0.05, 0.025)), ("duck", (-0.08, -0.06, 0.03)))


@pytest.fixture(scope="session")
def frame():
    """One 320x240 view of the scene: what a cell's camera gives, and the simulator's own cloud."""
    from sim.scene import ObjectSpec, SceneSpec, build_scene
    from sim.world import CameraSpec

    objs = tuple(ObjectSpec(o, 1.0, p, (0.0, 0.0, 0.0, 1.0)) for o, p in _OBJECTS)
    cam = CameraSpec(distance=0.8, tilt=np.radians(25.0), azimuth=0.7, width=320, height=240)
    scene = build_scene(SceneSpec(seed=0, object_set="pybullet", objects=objs, camera=cam))
    try:
        data = scene.render()
        seg = data.segmentation
        inst = np.full(seg.shape, -1, np.int64)
        for i, b in enumerate(scene.bodies):
            inst[seg == b.uid] = i
    finally:
        scene.world.close()
    mask = (inst + 1).astype(np.int32)  # segmentation-mask convention: 0 = background
    labels = np.where(data.labels >= 0, data.labels + 1, -1)  # the same ids on the cloud path
    return data, mask, labels
