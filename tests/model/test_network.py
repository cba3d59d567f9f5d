"""The paper's central claims, numerically: equivariant encoding, score == re-encode, rigid invariance."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from model import GraspEvaluator
from model.config import CONFIGS
from model.encoder import EquivariantEncoder
from model.network import build_network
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


def _pooled(k: int) -> GraspEvaluator:
    from model.config import get_config

    return _sensitive(GraspEvaluator.load(config=get_config("equigqnet", n_points=256, pool_k=k), random_init=True))


def test_pool_k_selects_the_points_nearest_the_closing_region():
    """closing_neighbours returns exactly the k crop points nearest t - c + z_c R e_z (numpy argsort)."""
    from model.fusion import CLOSING_CENTRE_Z, closing_neighbours

    rng = np.random.default_rng(7)
    pts = rng.normal(scale=0.04, size=(3, 200, 3)).astype(np.float32)
    R = random_rotations(3, rng).astype(np.float32)
    t = rng.normal(scale=0.02, size=(3, 3)).astype(np.float32)
    got = closing_neighbours(torch.from_numpy(pts), torch.from_numpy(R), torch.from_numpy(t), 17).numpy()
    for m in range(3):
        centre = t[m] + CLOSING_CENTRE_Z * R[m][:, 2]
        want = np.argsort(((pts[m] - centre) ** 2).sum(1))[:17]
        assert set(got[m]) == set(want)


def test_pool_k_equals_the_paper_at_n_and_differs_below(cloud):
    """pool_k = N is the paper's MAF bit for bit; pool_k < N changes the scores (it is a different
    model), and the shared path still equals re-encoding each grasp's crop."""
    rng = np.random.default_rng(8)
    centers = np.array([[0.0, 0.0, 0.0], [0.02, -0.01, 0.03]], np.float32)
    R, t, crop = random_rotations(6, rng), rng.normal(scale=0.03, size=(6, 3)), np.array([0, 1, 0, 1, 1, 0])
    torch.manual_seed(0)
    full = _pooled(256)
    paper = GraspEvaluator(build_network(replace(full.config, pool_k=0)), replace(full.config, pool_k=0), "paper")
    paper.net.load_state_dict(full.net.state_dict())
    a = full.score(full.encode(cloud, centers), R, t, crop).logits
    b = paper.score(paper.encode(cloud, centers), R, t, crop).logits
    np.testing.assert_array_equal(a, b)
    local = GraspEvaluator(build_network(replace(full.config, pool_k=32)), replace(full.config, pool_k=32), "local")
    local.net.load_state_dict(full.net.state_dict())
    fast = local.score(local.encode(cloud, centers), R, t, crop)
    assert np.abs(fast.logits - a).max() > 0.01 * np.abs(a).max()  # far above float noise (1e-6)
    ref = local.score_reencode(cloud, centers, R, t, crop)
    rel = np.abs(fast.logits - ref.logits).max() / np.abs(ref.logits).max()
    assert rel < 1e-4, rel


def test_pool_k_scores_are_invariant_under_a_rigid_motion(cloud):
    ev = _pooled(48)
    rng = np.random.default_rng(9)
    centers = np.zeros((1, 3), np.float32)
    R, t = random_rotations(5, rng), rng.normal(scale=0.03, size=(5, 3))
    R0, t0 = random_rotations(1, rng)[0], np.array([0.4, -0.2, 0.7])
    base = ev.score(ev.encode(cloud, centers), R, t)
    moved = ev.score(ev.encode(cloud @ R0.T + t0, centers @ R0.T + t0), R0 @ R, t @ R0.T + t0)
    assert np.ptp(base.logits, axis=0).min() > 0.05
    assert np.abs(moved.logits - base.logits).max() / np.abs(base.logits).max() < 1e-4


def test_pool_k_is_validated():
    from model.config import get_config

    with pytest.raises(ValueError, match="pool_k"):
        get_config("equigqnet", n_points=256, pool_k=300)
    with pytest.raises(ValueError, match="pool_k"):
        get_config("pointnetgpd_light", pool_k=64)
    with pytest.raises(ValueError, match="pool_k"):
        get_config("equigqnet", pool_k=-1)
    assert get_config("equigqnet", pool_k=64).same_parameters(get_config("equigqnet"))
    assert not get_config("equigqnet", proj_dim=256).same_parameters(get_config("equigqnet"))


def test_closing_centre_matches_the_hand_geometry():
    """model/ keeps its own copy of the closing region's centre (planners/ imports model/); it
    must stay the centre of planners.hand.closing_region."""
    from model.fusion import CLOSING_CENTRE_Z
    from planners.hand import closing_region

    lo, hi = closing_region()
    assert CLOSING_CENTRE_Z == pytest.approx(0.5 * (lo[2] + hi[2])) and lo[0] == pytest.approx(-hi[0])


def test_pool_metric_hand_picks_the_k_points_nearest_in_the_scaled_grasp_frame():
    """'hand': the k crop points nearest by |D^-1 (R^T (p - t) - b)| (numpy argsort), so a point
    under an open finger (x = 40 mm) wins over one 20 mm off the centre along y."""
    from model.config import get_config
    from model.fusion import closing_neighbours

    box = get_config("equigqnet").gpd_region  # (h_x, h_y, z_0, z_1)
    rng = np.random.default_rng(17)
    pts = rng.normal(scale=0.04, size=(3, 200, 3)).astype(np.float32)
    R = random_rotations(3, rng).astype(np.float32)
    t = rng.normal(scale=0.02, size=(3, 3)).astype(np.float32)
    got = closing_neighbours(torch.from_numpy(pts), torch.from_numpy(R), torch.from_numpy(t), 17, box=box).numpy()
    hx, hy, z0, z1 = box
    for m in range(3):
        local = (pts[m] - t[m]) @ R[m]
        d = (((local - [0, 0, (z0 + z1) / 2]) / [hx, hy, (z1 - z0) / 2]) ** 2).sum(1)
        assert set(got[m]) == set(np.argsort(d)[:17])
    # identity grasp at the origin: a finger point against an off-axis point nearer the centre
    finger, side = [0.04, 0.0, -0.03], [0.0, 0.02, -0.03]
    p = torch.tensor([[finger, side]], dtype=torch.float32)
    eye, zero = torch.eye(3)[None], torch.zeros(1, 3)
    assert closing_neighbours(p, eye, zero, 1, box=box).tolist() == [[0]]
    assert closing_neighbours(p, eye, zero, 1).tolist() == [[1]]  # 'sphere' keeps the nearer one


def test_pool_metric_hand_keeps_equivariance_and_the_shared_path(cloud):
    """With 'hand' the shared path still equals re-encoding, scores are invariant under a rigid
    motion, and they differ from 'sphere' with the same weights (another set of points)."""
    rng = np.random.default_rng(18)
    centers = np.array([[0.0, 0.0, 0.0], [0.02, -0.01, 0.03]], np.float32)
    R, t, crop = random_rotations(6, rng), rng.normal(scale=0.03, size=(6, 3)), np.array([0, 1, 0, 1, 1, 0])
    torch.manual_seed(0)
    sphere = _pooled(32)
    cfg = replace(sphere.config, pool_metric="hand")
    hand = GraspEvaluator(build_network(cfg), cfg, "hand")
    hand.net.load_state_dict(sphere.net.state_dict())
    hand.net.eval()
    fast = hand.score(hand.encode(cloud, centers), R, t, crop)
    ref = hand.score_reencode(cloud, centers, R, t, crop)
    assert np.abs(fast.logits - ref.logits).max() / np.abs(ref.logits).max() < 1e-4
    other = sphere.score(sphere.encode(cloud, centers), R, t, crop)
    assert np.abs(fast.logits - other.logits).max() > 0.005 * np.abs(other.logits).max()  # float noise: 1e-6
    R0, t0 = random_rotations(1, rng)[0], np.array([0.4, -0.2, 0.7])
    moved = hand.score(hand.encode(cloud @ R0.T + t0, centers @ R0.T + t0), R0 @ R, t @ R0.T + t0, crop)
    assert np.abs(moved.logits - fast.logits).max() / np.abs(fast.logits).max() < 1e-4


def test_pool_metric_is_validated():
    from model.config import get_config

    with pytest.raises(ValueError, match="pool_metric"):
        get_config("equigqnet", pool_k=64, pool_metric="cube")
    with pytest.raises(ValueError, match="pool_metric"):
        get_config("equigqnet", pool_metric="hand")  # pool_k 0: nothing to choose
    assert get_config("equigqnet", pool_k=64, pool_metric="hand").same_parameters(get_config("equigqnet", pool_k=64))


def test_point_local_keeps_equivariance_and_the_shared_path(cloud):
    """With the grasp-frame coordinates in MAF (trained-looking, non-zero W_p) the shared path
    still equals re-encoding, the scores are invariant under a rigid motion of the scene, and
    W_p changes them (the coordinates are read)."""
    rng = np.random.default_rng(19)
    centers = np.array([[0.0, 0.0, 0.0], [0.02, -0.01, 0.03]], np.float32)
    R, t, crop = random_rotations(6, rng), rng.normal(scale=0.03, size=(6, 3)), np.array([0, 1, 0, 1, 1, 0])
    torch.manual_seed(0)
    plain = _pooled(32)
    cfg = replace(plain.config, point_local=True)
    ev = GraspEvaluator(build_network(cfg), cfg, "local")
    ev.net.load_state_dict({**plain.net.state_dict(), "maf.mix.W_p": 0.5 * torch.randn(sum(cfg.maf_widths), 3)})
    ev.net.eval()
    fast = ev.score(ev.encode(cloud, centers), R, t, crop)
    ref = ev.score_reencode(cloud, centers, R, t, crop)
    assert np.abs(fast.logits - ref.logits).max() / np.abs(ref.logits).max() < 1e-4
    other = plain.score(plain.encode(cloud, centers), R, t, crop)
    assert np.abs(fast.logits - other.logits).max() > 0.005 * np.abs(other.logits).max()
    R0, t0 = random_rotations(1, rng)[0], np.array([0.4, -0.2, 0.7])
    moved = ev.score(ev.encode(cloud @ R0.T + t0, centers @ R0.T + t0), R0 @ R, t @ R0.T + t0, crop)
    assert np.abs(moved.logits - fast.logits).max() / np.abs(fast.logits).max() < 1e-4


def test_grasp_frame_points_are_the_points_in_the_grasp_frame():
    from model.fusion import grasp_frame_points

    rng = np.random.default_rng(20)
    pts = rng.normal(scale=0.04, size=(2, 5, 3))
    R, t = random_rotations(2, rng), rng.normal(scale=0.02, size=(2, 3))
    got = grasp_frame_points(torch.from_numpy(pts), torch.from_numpy(R), torch.from_numpy(t)).numpy()
    for m in range(2):  # p = t + R local
        assert np.allclose(t[m] + got[m] @ R[m].T, pts[m], atol=1e-12)
