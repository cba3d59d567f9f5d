"""The paper's central claims, numerically: equivariant encoding, score == re-encode, rigid invariance."""
import numpy as np
import pytest
import torch

from model import GraspEvaluator
from model.config import CONFIGS
from model.encoder import EquivariantEncoder
from model.pose import random_rotations
from tests.model.conftest import shape_cloud
from tests.model.equivariance import assert_equivariant


def _sensitive(ev: GraspEvaluator) -> GraspEvaluator:
    """Scale the last layer so random-init logits spread over several units; the identities we test
    hold for any weights, and a spread makes relative errors meaningful."""
    with torch.no_grad():
        ev.net.head.mlp[-1].weight.mul_(200.0)
    return ev


@pytest.mark.parametrize("encoder", ["gvn", "vn"])
def test_encoder_is_so3_equivariant(encoder):
    cfg = CONFIGS["equigqnet" if encoder == "gvn" else "e_vn_dgcnn"]
    enc = EquivariantEncoder(cfg).eval()
    X = torch.from_numpy(shape_cloud(1024, np.random.default_rng(0))[None]) / 0.1
    err = assert_equivariant(enc, X, n_rotations=3)
    assert err < 1e-4


@pytest.mark.parametrize("config", ["equigqnet", "e_vn_dgcnn"])
def test_score_equals_reencode(cloud, config):
    """Rotating cached features (F R_j) == rotating the crop into each grasp frame and re-encoding."""
    ev = _sensitive(GraspEvaluator.load(config=config, random_init=True))
    rng = np.random.default_rng(3)
    centers = np.array([[0.0, 0.0, 0.0], [0.02, -0.01, 0.03]], np.float32)
    enc = ev.encode(cloud, centers)
    M = 6
    R = random_rotations(M, rng)
    t = rng.normal(scale=0.03, size=(M, 3))
    crop = np.array([0, 1, 0, 1, 1, 0])
    fast = ev.score(enc, R, t, crop)
    ref = ev.score_reencode(cloud, centers, R, t, crop)
    spread = np.ptp(ref.logits, axis=0)
    assert spread.min() > 0.1, "logits must vary across poses for the comparison to mean anything"
    rel = np.abs(fast.logits - ref.logits).max() / np.abs(ref.logits).max()
    assert rel < 1e-4, rel
    np.testing.assert_allclose(fast.score, ref.score, atol=1e-5)


@pytest.mark.parametrize("config", ["equigqnet", "early_fusion_c", "pointnetgpd_light", "pointnetgpd_published",
                                    "graspgen", "a_global_dgcnn"])
def test_scores_invariant_under_a_rigid_motion_of_everything(cloud, config):
    """Moving cloud, crop centres and grasps by one rigid transform leaves every score unchanged
    (models that fuse the pose in the crop's own frame are only invariant to translations)."""
    ev = _sensitive(GraspEvaluator.load(config=config, random_init=True))
    rng = np.random.default_rng(4)
    centers = np.array([[0.0, 0.0, 0.0]], np.float32)
    M = 5
    R = random_rotations(M, rng)
    t = rng.normal(scale=0.03, size=(M, 3))
    rotate = config in ("equigqnet", "early_fusion_c", "pointnetgpd_light", "pointnetgpd_published")
    R0 = random_rotations(1, rng)[0] if rotate else np.eye(3)
    t0 = np.array([0.4, -0.2, 0.7])
    base = ev.score(ev.encode(cloud, centers), R, t)
    moved_cloud = cloud @ R0.T + t0
    moved = ev.score(ev.encode(moved_cloud, centers @ R0.T + t0), R0 @ R, t @ R0.T + t0)
    assert np.ptp(base.logits, axis=0).min() > 0.05
    rel = np.abs(moved.logits - base.logits).max() / np.abs(base.logits).max()
    # the early-fusion DGCNN sees the crop in the grasp frame, so it is invariant too; float32 crop
    # boundaries and FPS can pick a neighbour differently, hence a looser bound for non-equivariant nets
    assert rel < (1e-4 if config == "equigqnet" else 2e-3), rel


def test_rotation_changes_scores_of_world_frame_models(cloud):
    """Sanity for the test above: a late-fusion model sees world orientation, so rotating the
    scene does change its scores -- the invariance of EquiGQNet is a property, not an accident."""
    ev = _sensitive(GraspEvaluator.load(config="graspgen", random_init=True))
    rng = np.random.default_rng(5)
    R = random_rotations(4, rng)
    t = rng.normal(scale=0.03, size=(4, 3))
    R0 = random_rotations(1, rng)[0]
    c = np.zeros((1, 3), np.float32)
    a = ev.score(ev.encode(cloud, c), R, t).logits
    b = ev.score(ev.encode(cloud @ R0.T, c), R0 @ R, t @ R0.T).logits
    assert np.abs(a - b).max() > 1e-2
