"""bench.maf_nearest (issue 17 lever): K = N is EquiGQNet's own scoring path, K < N changes the
max-pool only."""
from __future__ import annotations

import numpy as np

from bench.maf_nearest import nearest_max_logits
from model.evaluator import GraspEvaluator
from model.pose import random_rotations
from tests.service.helpers import tiny_checkpoint


def test_all_points_reproduce_the_evaluator_and_fewer_change_the_scores(tmp_path):
    ev = GraspEvaluator.from_checkpoint(tiny_checkpoint(tmp_path / "tiny.pt"))
    rng = np.random.default_rng(0)
    pts = (rng.normal(size=(500, 3)) * 0.03).astype(np.float32)
    enc = ev.encode(pts, np.zeros((1, 3), np.float32))
    R = random_rotations(12, rng).astype(np.float32)
    t = (rng.normal(size=(12, 3)) * 0.01).astype(np.float32)
    idx = np.zeros(12, dtype=np.int64)
    want = ev._run(enc, R, t, idx, reencode=False)
    np.testing.assert_allclose(nearest_max_logits(ev, enc, R, t, idx, ev.n_points), want, rtol=1e-5, atol=1e-5)
    few = nearest_max_logits(ev, enc, R, t, idx, 8)
    assert few.shape == want.shape and np.abs(few - want).max() > 1e-4


def test_a_checkpoint_that_already_pools_over_k_points_is_refused(tmp_path):
    import dataclasses

    import pytest

    from model.network import build_network

    base = GraspEvaluator.from_checkpoint(tiny_checkpoint(tmp_path / "tiny.pt"))
    cfg = dataclasses.replace(base.config, pool_k=8)
    ev = GraspEvaluator(build_network(cfg), cfg, "pooled")
    pts = (np.random.default_rng(1).normal(size=(200, 3)) * 0.03).astype(np.float32)
    enc = ev.encode(pts, np.zeros((1, 3), np.float32))
    R, t = np.eye(3, dtype=np.float32)[None], np.zeros((1, 3), np.float32)
    with pytest.raises(ValueError, match="^weights: .* already pools over pool_k=8"):
        nearest_max_logits(ev, enc, R, t, np.zeros(1, dtype=np.int64), 4)
