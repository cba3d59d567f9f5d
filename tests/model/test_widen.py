"""model.widen: more retained equivariant channels without losing what a checkpoint computes."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from model.config import get_config
from model.network import build_network
from model.widen import can_widen, widen_state
from model.pose import random_rotations


def _poses(m: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    R = torch.as_tensor(random_rotations(m, rng), dtype=torch.float32)
    return R, torch.as_tensor(0.02 * rng.standard_normal((m, 3)), dtype=torch.float32)


@pytest.mark.parametrize("pool_k,grow", [(0, {"equiv_widths": (3, 2, 4, 2)}), (16, {"equiv_widths": (3, 2, 4, 2)}),
                                         (16, {"point_hidden": 8}), (0, {"equiv_widths": (1, 1, 4, 1), "point_hidden": 8}),
                                         (16, {"point_local": True, "equiv_widths": (1, 1, 4, 1)})])
def test_widened_network_scores_exactly_as_the_narrow_one(pool_k, grow):
    """The grown state (wider retained channels, an added point-wise layer, or both) computes the
    same logits (cached path and re-encoding path) on random crops and poses, and carries the
    checkpoint's weights in the old channels' slots."""
    old = get_config("equigqnet", n_points=64, pool_k=pool_k)
    new = replace(old, **grow)
    narrow = build_network(old)
    with torch.no_grad():  # BatchNorm statistics away from their init, so a wrong copy would show
        for mod in narrow.modules():
            if isinstance(mod, torch.nn.BatchNorm1d):
                mod.running_mean.uniform_(-0.5, 0.5)
                mod.running_var.uniform_(0.5, 2.0)
    narrow.eval()
    wide = build_network(new)
    wide.load_state_dict(widen_state(narrow.state_dict(), old, new, seed=3))
    wide.eval()
    g = torch.Generator().manual_seed(1)
    pts = 0.04 * torch.randn(2, 64, 3, generator=g)
    R, t = _poses(10)
    idx = torch.arange(10) % 2
    with torch.inference_mode():
        a = narrow.forward_cached([c[idx] for c in narrow.encode(pts)], R, t)
        b = wide.forward_cached([c[idx] for c in wide.encode(pts)], R, t)
        c = wide.forward_points(pts[idx], R, t)
    assert a.abs().max() > 0.05  # not a degenerate all-zero output
    assert torch.allclose(a, b, atol=1e-5) and torch.allclose(a, c, atol=1e-4)
    assert sum(p.numel() for p in wide.parameters()) > sum(p.numel() for p in narrow.parameters())
    # level 2 went 1 -> 4 retained channels: MixConv's new columns start at zero, the old one is copied
    W_new, W_old = wide.maf.mix.W_x[2], narrow.maf.mix.W_x[2]
    assert W_new.shape == (W_old.shape[0], 3 * new.equiv_widths[2]) and torch.equal(W_new[:, :3], W_old)
    assert not W_new[:, 3:].any()
    if new.point_hidden:  # the added layer: a fresh hidden layer, its output at zero
        assert wide.maf.point_mlp[0].weight.abs().sum() > 0 and not wide.maf.point_mlp[2].weight.any()
    if new.point_local:  # the grasp-frame block: every level's outputs read 3 more inputs, at zero
        assert wide.maf.mix.W_p.shape == (sum(new.maf_widths), 3) and not wide.maf.mix.W_p.any()


def _backward_once(net, seed: int):
    """One training-mode forward/backward of score 0 on 4 random grasps of a 32-point crop;
    returns the inputs and the scores before any step."""
    net.train()
    g = torch.Generator().manual_seed(seed)
    pts = 0.04 * torch.randn(4, 32, 3, generator=g)
    R, t = _poses(4, seed=seed)
    before = net.forward_points(pts, R, t).detach()
    net.forward_points(pts, R, t)[:, 0].sum().backward()
    return pts, R, t, before


def test_widened_channels_learn():
    """The new channels are not dead: one backward pass gives MixConv's zero columns and the added
    layer's zero output a gradient, and one SGD step then changes the grown network's output."""
    old = get_config("equigqnet", n_points=32)
    new = replace(old, equiv_widths=(2, 2, 2, 2), point_hidden=8)
    wide = build_network(new)
    wide.load_state_dict(widen_state(build_network(old).state_dict(), old, new))
    pts, R, t, before = _backward_once(wide, seed=2)
    grad = wide.maf.mix.W_x[3].grad
    assert grad is not None and grad[:, 3:].abs().sum() > 1e-6
    assert wide.maf.point_mlp[2].weight.grad.abs().sum() > 1e-6
    with torch.no_grad():
        for p in wide.parameters():
            if p.grad is not None:
                p -= 0.1 * p.grad
    assert (wide.forward_points(pts, R, t) - before).abs().max() > 1e-4


@pytest.mark.parametrize("change", [
    {"equiv_widths": (1, 1, 1), "prop_widths": (10, 10), "maf_widths": (30, 30, 63)},  # fewer levels
    {"equiv_widths": (2, 1, 2, 2)},       # a level narrowed
    {"proj_dim": 256},                    # another weight-bearing field
    {"encoder": "vn"},                    # VN's layers are not GVN's
    {"point_hidden": 4},                  # a point-wise layer resized (the checkpoint has 8)
    {"point_hidden": 0},                  # ... or taken away
    {"point_local": False},               # the grasp-frame block taken away (the checkpoint has it)
])
def test_widening_refuses_anything_but_wider_retained_channels(change):
    old = get_config("equigqnet", n_points=32)
    narrow = replace(old, equiv_widths=(2, 2, 2, 2)) if change.get("equiv_widths") == (2, 1, 2, 2) else \
        replace(old, point_hidden=8) if "point_hidden" in change else \
        replace(old, pool_k=16, point_local=True) if "point_local" in change else old
    new = replace(narrow, **change)
    assert not can_widen(narrow, new)
    with pytest.raises(ValueError, match="new"):
        widen_state(build_network(narrow).state_dict(), narrow, new)
    assert can_widen(old, replace(old, equiv_widths=(1, 2, 1, 3), pool_k=8))  # pool_k carries no weights


def test_point_local_learns_and_is_refused_without_pool_k():
    """The grasp-frame block starts at zero, gets a gradient, and one SGD step moves the scores;
    without pool_k (no points in the cache) or off the EquiGQNet family it is refused by name."""
    cfg = get_config("equigqnet", n_points=32, pool_k=16, point_local=True)
    net = build_network(cfg)
    pts, R, t, before = _backward_once(net, seed=4)
    assert net.maf.mix.W_p.grad.abs().sum() > 1e-6
    with torch.no_grad():
        net.maf.mix.W_p -= 0.5 * net.maf.mix.W_p.grad
    assert (net.forward_points(pts, R, t) - before).abs().max() > 1e-4
    with pytest.raises(ValueError, match="point_local.*pool_k=0"):
        get_config("equigqnet", point_local=True)
    with pytest.raises(ValueError, match="point_local"):
        get_config("pointnetgpd_light", point_local=True)


def test_point_hidden_is_refused_off_the_equigqnet_family_or_negative():
    with pytest.raises(ValueError, match="point_hidden"):
        get_config("equigqnet", point_hidden=-1)
    with pytest.raises(ValueError, match="point_hidden"):
        get_config("pointnetgpd_light", point_hidden=16)
    assert build_network(get_config("equigqnet", n_points=32)).maf.point_mlp is None  # the paper's MAF by default
