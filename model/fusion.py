"""Grasp-frame alignment (paper eqs. feature_alignment, aligned_translation) and Mid-level Action
Fusion (eqs. mixconv, maf_aggregation)."""
from __future__ import annotations

import torch
from torch import nn

from model.layers import MixConv

__all__ = ["align_features", "aligned_translation", "pose9d", "MidLevelActionFusion", "QualityHead"]


def align_features(F_equiv: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """``F_canon,ij = F_equiv,i R_j`` (eq. feature_alignment).

    F_equiv (M, N, C, 3) cached crop features (already gathered per grasp), R (M, 3, 3) grasp
    rotations -> (M, N, C, 3). By equivariance this equals re-encoding the crop rotated into the
    grasp frame, ``P_bar R_j`` (rows), i.e. ``R_j^T p`` per point.
    """
    return torch.matmul(F_equiv, R.unsqueeze(1))


def aligned_translation(R: torch.Tensor, t_rel: torch.Tensor) -> torch.Tensor:
    """``a_ij = -R_j^T (t_j - c_i)`` (eq. aligned_translation): the crop origin in the grasp frame.

    R (M, 3, 3), t_rel = t_j - c_i (M, 3) -> (M, 3).
    """
    return -torch.einsum("mji,mj->mi", R, t_rel)


def pose9d(R: torch.Tensor, t_rel: torch.Tensor) -> torch.Tensor:
    """The 9-D pose used by late fusion and by CEM: ``[t_rel, R[:, 0], R[:, 1]]``. (M, 9)."""
    return torch.cat([t_rel, R[:, :, 0], R[:, :, 1]], dim=-1)


class MidLevelActionFusion(nn.Module):
    """MAF: per level ``F_ij^(l) = MixConv^(l)([F^(l)_canon,ij ; 1_N a_ij^T])``, then
    ``H_ij = Linear([F_ij^(l)]_l)`` and ``h_ij = [max_n H_ij,n ; mean_n H_ij,n]``.

    feats: L tensors (M, N, D_l) (aligned vector features flattened, D_l = 3 C_equiv^(l));
    action: (M, D_a) broadcast over the N points (D_a = 0 when translation is fused elsewhere).
    Returns (M, 2 * proj_dim).
    """

    def __init__(self, dims_in: list[int], d_action: int, widths: tuple[int, ...], proj_dim: int,
                 negative_slope: float = 0.2) -> None:
        super().__init__()
        self.mix = nn.ModuleList(MixConv(d, d_action, w, negative_slope) for d, w in zip(dims_in, widths))
        self.proj = nn.Linear(sum(widths), proj_dim)

    def forward(self, feats: list[torch.Tensor], action: torch.Tensor | None) -> torch.Tensor:
        x = torch.cat([mix(f, action) for mix, f in zip(self.mix, feats)], dim=-1)  # (M, N, sum widths)
        H_max = self.proj(x).amax(dim=1)  # (M, proj)
        # mean_n(W x_n + b) = W mean_n(x_n) + b: the same mean pool without a second pass over H.
        H_mean = self.proj(x.mean(dim=1))
        return torch.cat([H_max, H_mean], dim=-1)


class QualityHead(nn.Module):
    """The lightweight MLP after pooling: (M, D) -> (M, 2) logits of robustness q and collision c."""

    def __init__(self, d_in: int, widths: tuple[int, ...], negative_slope: float = 0.2) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for w in widths:
            layers += [nn.Linear(d_in, w), nn.LeakyReLU(negative_slope)]
            d_in = w
        layers.append(nn.Linear(d_in, 2))
        self.mlp = nn.Sequential(*layers)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.mlp(h)
