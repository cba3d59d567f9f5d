"""Grasp-frame alignment (paper eqs. feature_alignment, aligned_translation) and Mid-level Action
Fusion (eqs. mixconv, maf_aggregation)."""
from __future__ import annotations

import torch
from torch import nn

from model.layers import MixConv

__all__ = ["align_features", "aligned_translation", "pose9d", "max_projection", "closing_neighbours", "grasp_frame_points",
           "CLOSING_CENTRE_Z",
           "MidLevelActionFusion", "QualityHead"]

#: metres along the approach axis from the TCP to the centre of the closing region
#: (CONVENTIONS.md "Hand geometry": z in [-0.05, 0], finger depth 0.05 m; planners/hand.py holds
#: the boxes, but model/ is imported by planners/ and cannot import it back)
CLOSING_CENTRE_Z = -0.025


def align_features(F_equiv: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """``F_canon,ij = F_equiv,i R_j`` (eq. feature_alignment).

    F_equiv (M, N, C, 3) cached crop features (already gathered per grasp), R (M, 3, 3) grasp
    rotations -> (M, N, C, 3), computed as one batched (N C x 3) @ (3 x 3) product per grasp. By equivariance this equals re-encoding the crop rotated into the
    grasp frame, ``P_bar R_j`` (rows), i.e. ``R_j^T p`` per point.
    """
    m, n, c, _ = F_equiv.shape
    return torch.bmm(F_equiv.reshape(m, n * c, 3), R).view(m, n, c, 3)


def aligned_translation(R: torch.Tensor, t_rel: torch.Tensor) -> torch.Tensor:
    """``a_ij = -R_j^T (t_j - c_i)`` (eq. aligned_translation): the crop origin in the grasp frame.

    R (M, 3, 3), t_rel = t_j - c_i (M, 3) -> (M, 3).
    """
    return -torch.einsum("mji,mj->mi", R, t_rel)


def pose9d(R: torch.Tensor, t_rel: torch.Tensor) -> torch.Tensor:
    """The 9-D pose used by late fusion and by CEM: ``[t_rel, R[:, 0], R[:, 1]]``. (M, 9)."""
    return torch.cat([t_rel, R[:, :, 0], R[:, :, 1]], dim=-1)


def closing_neighbours(points: torch.Tensor, R: torch.Tensor, t_rel: torch.Tensor, k: int,
                       box: tuple[float, float, float, float] | None = None) -> torch.Tensor:
    """Indices (M, k) of the k crop points nearest each grasp's closing-region centre
    ``t_j - c_i + z_c R_j e_z`` (z_c = CLOSING_CENTRE_Z), by Euclidean distance; with ``box``
    ``(h_x, h_y, z_0, z_1)`` (the grasp-frame box of ``ModelConfig.gpd_region``), by the distance
    ``|D^-1 (R_j^T (p - t_j) - b)|`` with b the box centre and D its half-extents, so that the
    K points spread over the box (the open fingers) instead of a ball around its centre.

    points (M, N, 3) centred crop points per grasp, R (M, 3, 3), t_rel (M, 3), metres. Not an
    equation of the paper: ``ModelConfig.pool_k`` restricts MAF's pooling to these points. Both
    distances are rotation-invariant, so equivariance holds. The ranking runs in fp32 whatever
    the scoring precision (bf16 positions would tie)."""
    if box is None:
        centre = (t_rel + CLOSING_CENTRE_Z * R[:, :, 2]).float()
        d = (points.float() - centre.unsqueeze(1)).square().sum(-1)  # (M, N)
    else:
        hx, hy, z0, z1 = box
        local = torch.bmm(points.float() - t_rel.float().unsqueeze(1), R.float())  # rows R^T (p - t)
        b = local.new_tensor([0.0, 0.0, 0.5 * (z0 + z1)])
        d = ((local - b) / local.new_tensor([hx, hy, 0.5 * (z1 - z0)])).square().sum(-1)
    return torch.topk(d, k, dim=1, largest=False, sorted=False).indices


def grasp_frame_points(points: torch.Tensor, R: torch.Tensor, t_rel: torch.Tensor) -> torch.Tensor:
    """``R_j^T (p_n - (t_j - c_i))``: each crop point in grasp j's frame (rows), metres.

    points (M, N, 3) centred crop points per grasp, R (M, 3, 3), t_rel = t_j - c_i (M, 3) ->
    (M, N, 3). Not an equation of the paper (``ModelConfig.point_local``): the coordinates the
    light PointNetGPD reads. A rigid motion of the scene moves p, t and R together, so they are
    invariant and EquiGQNet stays equivariant."""
    return torch.bmm(points - t_rel.unsqueeze(1), R)


#: grasps per chunk of the max-pooled projection in training: 8 x 512 points x 512 channels of
#: output stay in the cache instead of an (M, N, 512) tensor kept for the backward pass.
MAX_PROJ_CHUNK = 8


class _MaxProjection(torch.autograd.Function):
    """``max_n (x_n W^T)`` with an argmax backward: of the (M, N, P) projection only the M x P
    maxima receive gradient, so the backward gathers those rows of x (for dW) and scatters rows
    of W (for dx) instead of two dense (M N) x P x D GEMMs through a dense max-pool gradient."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
        Wc = W.to(x.dtype)
        vals, idx = [], []
        for s in range(0, len(x), MAX_PROJ_CHUNK):
            v, i = torch.matmul(x[s:s + MAX_PROJ_CHUNK], Wc.t()).max(dim=1)
            vals.append(v)
            idx.append(i)
        out, arg = torch.cat(vals), torch.cat(idx)  # (M, P)
        ctx.save_for_backward(x, W, arg)
        return out

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        x, W, arg = ctx.saved_tensors
        m, n, d = x.shape
        rows = (arg + torch.arange(m, device=x.device).unsqueeze(1) * n).reshape(-1)  # (M P) rows of x
        acc = torch.promote_types(W.dtype, torch.float32)
        gx = gW = None
        if ctx.needs_input_grad[0]:  # dx[m, arg[m, p]] += g[m, p] W[p]
            # accumulated in fp32: a point that holds the maximum of many channels sums many rows
            src = (g.unsqueeze(-1).to(acc) * W.to(acc).unsqueeze(0)).reshape(-1, d)
            gx = torch.zeros(m * n, d, device=x.device, dtype=acc).index_add_(0, rows, src).view(m, n, d).to(x.dtype)
        if ctx.needs_input_grad[1]:  # dW[p] = sum_m g[m, p] x[m, arg[m, p]]
            xs = x.reshape(m * n, d).index_select(0, rows).view(m, -1, d)
            gW = torch.einsum("mp,mpd->pd", g.to(acc), xs.to(acc)).to(W.dtype)
        return gx, gW


def max_projection(x: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """``max_n H_ij,n`` without its bias, ``H_ij,n = W F_ij,n`` (eq. maf_aggregation's max half):
    x (M, N, D) point features, W (P, D) -> (M, P). Computed in chunks of grasps, in x's dtype
    (bf16 under autocast, W cast to it) when training. The gradient goes to one maximal point per channel (as
    ``torch.max``); ``amax`` would split it among tied points, which bf16 makes common."""
    if len(x) and torch.is_grad_enabled() and (x.requires_grad or W.requires_grad):
        return _MaxProjection.apply(x, W)
    # inference (and an empty batch): the evaluator already hands over cache-sized chunks
    return torch.matmul(x, W.to(x.dtype).t()).amax(dim=1)


class MidLevelActionFusion(nn.Module):
    """MAF (eqs. mixconv, maf_aggregation): ``F_ij^(l) = MixConv^(l)([F_canon,ij^(l) ; 1_N a_ij^T])``,
    ``H_ij = Linear([F_ij^(l)]_l)``, ``h_ij = [max_n H_ij,n ; mean_n H_ij,n]``.

    feats (M, N, sum_l d_l): every level's aligned features, flattened and concatenated
    (d_l = 3 C_equiv^(l)), then ``d_point`` per-point inputs (``ModelConfig.point_local``);
    action (M, d_a) broadcast over the N points, or None. Returns (M, 2 * proj_dim).
    """

    def __init__(self, dims_in: list[int], d_action: int, widths: tuple[int, ...], proj_dim: int,
                 negative_slope: float = 0.2, point_hidden: int = 0, d_point: int = 0) -> None:
        super().__init__()
        self.mix = MixConv(dims_in, d_action, widths, negative_slope, d_point=d_point)
        d = sum(widths)
        # ModelConfig.point_hidden: not in the paper. The output layer starts at zero, so a network
        # built with it computes what it did without it until training moves it (model/widen.py).
        self.point_mlp = None
        if point_hidden:
            self.point_mlp = nn.Sequential(nn.Linear(d, point_hidden), nn.LeakyReLU(negative_slope),
                                           nn.Linear(point_hidden, d))
            nn.init.zeros_(self.point_mlp[2].weight)
            nn.init.zeros_(self.point_mlp[2].bias)
        self.proj = nn.Linear(d, proj_dim)

    def forward(self, feats: torch.Tensor, action: torch.Tensor | None) -> torch.Tensor:
        x = self.mix(feats, action)  # (M, N, sum widths)
        if self.point_mlp is not None:
            x = x + self.point_mlp(x)  # residual: levels mix per point before the pools
        W, b = self.proj.weight, self.proj.bias
        # The projection of every point is the hot GEMM of the model. The bias is constant over n,
        # so max_n(W x_n + b) = max_n(W x_n) + b and mean_n(W x_n + b) = W mean_n(x_n) + b: the
        # pooled results are the paper's, without a bias pass or a second pass over H.
        H_max = max_projection(x, W) + b  # (M, proj)
        # the mean as a GEMM with a ones row: accumulates in fp32 without copying a bf16 x to fp32
        ones = x.new_full((len(x), 1, x.shape[1]), 1.0 / x.shape[1])
        H_mean = self.proj(torch.bmm(ones, x).squeeze(1))
        return torch.cat([H_max, H_mean], dim=-1)


class QualityHead(nn.Module):
    """The lightweight MLP after pooling: (M, D) -> (M, 2) logits of robustness q and collision c.
    ``pointnet_cls``: PointNet's classifier instead (Linear-BN-ReLU), as PointNetGPD publishes it."""

    def __init__(self, d_in: int, widths: tuple[int, ...], negative_slope: float = 0.2,
                 pointnet_cls: bool = False) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for w in widths:
            layers += ([nn.Linear(d_in, w), nn.BatchNorm1d(w), nn.ReLU()] if pointnet_cls
                       else [nn.Linear(d_in, w), nn.LeakyReLU(negative_slope)])
            d_in = w
        layers.append(nn.Linear(d_in, 2))
        self.mlp = nn.Sequential(*layers)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.mlp(h)
