"""Crop encoders: the Equivariant EdgeConv encoder (GVN or VN nonlinearity) and the scalar DGCNN
used by the non-equivariant ablations. Both return the retained per-level features
``[F_equiv^(1), ..., F_equiv^(L)]`` (paper eq. equivariant_edgeconv).
"""
from __future__ import annotations

import torch
from torch import nn

from model.config import ModelConfig
from model.graph import gather_neighbors, knn
from model.layers import GVN, VNLinearLeakyReLU

__all__ = ["EquivariantEdgeConv", "EquivariantEncoder", "EdgeConv", "DGCNNEncoder", "build_encoder"]


class EquivariantEdgeConv(nn.Module):
    """One level l of the Equivariant EdgeConv encoder.

    ``Delta f_nm = f_prop,m - f_prop,n``; ``h_nm = GVN([Delta f_nm, f_prop,n])``;
    ``[f_equiv,n ; f_prop,n] = MeanPool_{m in N_n}(h_nm)`` with the kNN set N_n recomputed from
    the propagated features of level l-1.

    F_prop^(l-1) (B, N, C, 3) -> (F_equiv^(l) (B, N, C_equiv, 3), F_prop^(l) (B, N, C_prop, 3)).
    Equivariant: ``EdgeConv(F R^T) = EdgeConv(F) R^T`` (the graph is rotation invariant).
    """

    def __init__(self, c_in: int, c_equiv: int, c_prop: int, k: int, nonlinearity: str = "gvn",
                 negative_slope: float = 0.2) -> None:
        super().__init__()
        self.k, self.c_equiv = k, c_equiv
        c_out = c_equiv + c_prop
        self.block = GVN(2 * c_in, c_out) if nonlinearity == "gvn" else VNLinearLeakyReLU(2 * c_in, c_out, negative_slope)

    def forward(self, F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, c, _ = F.shape
        idx = knn(F.reshape(b, n, 3 * c), self.k)  # (B, N, k)
        f_m = gather_neighbors(F, idx)  # (B, N, k, C, 3)
        f_n = F.unsqueeze(2).expand_as(f_m)
        h = self.block(torch.cat([f_m - f_n, f_n], dim=-2)).mean(dim=2)  # (B, N, C_equiv + C_prop, 3)
        return h[..., : self.c_equiv, :], h[..., self.c_equiv :, :]


class EquivariantEncoder(nn.Module):
    """L Equivariant EdgeConv levels; ``F_prop^(0) = P_bar`` (the centred crop as one vector channel).

    points (B, N, 3) -> list of L tensors F_equiv^(l) (B, N, C_equiv^(l), 3).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        widths_in = (1,) + tuple(cfg.prop_widths)
        props = tuple(cfg.prop_widths) + (0,)  # the last level propagates nothing
        self.levels = nn.ModuleList(
            EquivariantEdgeConv(ci, ce, cp, cfg.k, cfg.encoder, cfg.leaky_slope)
            for ci, ce, cp in zip(widths_in, cfg.equiv_widths, props)
        )

    def forward(self, points: torch.Tensor) -> list[torch.Tensor]:
        F = points.unsqueeze(-2)  # (B, N, 1, 3)
        out = []
        for level in self.levels:
            f_equiv, F = level(F)
            out.append(f_equiv)
        return out


class EdgeConv(nn.Module):
    """Scalar DGCNN level with the same edge rule and mean pooling as the equivariant one.

    Following VN, a level with C vector channels corresponds to 3C scalar channels, so both
    encoders carry the same number of floats per point. F (B, N, D) -> ((B, N, De), (B, N, Dp)).
    """

    def __init__(self, d_in: int, d_equiv: int, d_prop: int, k: int, negative_slope: float = 0.2) -> None:
        super().__init__()
        self.k, self.d_equiv, d_out = k, d_equiv, d_equiv + d_prop
        self.linear = nn.Linear(2 * d_in, d_out, bias=False)
        self.bn = nn.BatchNorm1d(d_out)
        self.act = nn.LeakyReLU(negative_slope)
        self.d_out = d_out

    def forward(self, F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        idx = knn(F, self.k)
        f_m = gather_neighbors(F, idx)  # (B, N, k, D)
        f_n = F.unsqueeze(2).expand_as(f_m)
        h = self.linear(torch.cat([f_m - f_n, f_n], dim=-1))
        h = self.act(self.bn(h.reshape(-1, self.d_out)).view(h.shape)).mean(dim=2)
        return h[..., : self.d_equiv], h[..., self.d_equiv :]


class DGCNNEncoder(nn.Module):
    """Scalar DGCNN counterpart: points (B, N, 3) -> list of L tensors (B, N, 3 C_equiv^(l))."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d_in = (3,) + tuple(3 * w for w in cfg.prop_widths)
        props = tuple(3 * w for w in cfg.prop_widths) + (0,)
        self.levels = nn.ModuleList(
            EdgeConv(di, 3 * ce, dp, cfg.k, cfg.leaky_slope) for di, ce, dp in zip(d_in, cfg.equiv_widths, props)
        )

    def forward(self, points: torch.Tensor) -> list[torch.Tensor]:
        F, out = points, []
        for level in self.levels:
            f_equiv, F = level(F)
            out.append(f_equiv)
        return out


def build_encoder(cfg: ModelConfig) -> nn.Module:
    return EquivariantEncoder(cfg) if cfg.encoder in ("gvn", "vn") else DGCNNEncoder(cfg)
