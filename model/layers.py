"""One class per operation. Vector features are (..., C, 3): C vector channels stored as rows, so a
rotation acts as ``V -> V R^T`` (paper, method.tex). Every vector layer here satisfies
``layer(V R^T) = layer(V) R^T`` for all R in SO(3) (checked by tests/model/test_equivariance.py).
"""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["EPS", "vn_linear", "VNLinear", "GVN", "VNBatchNorm", "VNLeakyReLU", "VNLinearLeakyReLU", "MixConv"]

#: guards norms and divisions of vector features.
EPS = 1e-6


def vn_linear(V: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """Channel mixing ``W V``: V (..., C, 3), W (C', C) -> (..., C', 3).

    Mixing channels never mixes the 3 spatial components, hence ``W (V R^T) = (W V) R^T``.
    """
    c = V.shape[-2]
    out = V.transpose(-1, -2).reshape(-1, c) @ W.t()  # (..*3, C')
    return out.view(*V.shape[:-2], 3, W.shape[0]).transpose(-1, -2)


def _init_weight(c_out: int, c_in: int) -> nn.Parameter:
    w = torch.empty(c_out, c_in)
    nn.init.kaiming_uniform_(w, a=math.sqrt(5))  # nn.Linear's default
    return nn.Parameter(w)


class VNLinear(nn.Module):
    """VN-Linear: ``V' = W V`` with V (..., C, 3) -> (..., C', 3); no bias (a bias breaks equivariance)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.weight = _init_weight(c_out, c_in)

    def forward(self, V: torch.Tensor) -> torch.Tensor:
        return vn_linear(V, self.weight)


class GVN(nn.Module):
    """Gated Vector Neurons (paper eq. GVN).

    ``K = W_K V``, ``Q = W_Q V``, ``g = sigma(W_g BN(diag(K Q^T)))``, ``GVN(V) = g (.) K``.

    V (..., C, 3) -> (..., C', 3). ``diag(K Q^T)`` holds the channel-wise inner products
    ``<K_c, Q_c>``, which are rotation invariant; the gate g is therefore invariant and
    ``GVN(V R^T) = GVN(V) R^T``. W_K, W_Q in R^{C' x C} are computed as one stacked matrix.
    """

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.c_out = c_out
        self.W_KQ = _init_weight(2 * c_out, c_in)  # rows [W_K; W_Q]
        self.bn = nn.BatchNorm1d(c_out)
        self.W_g = nn.Linear(c_out, c_out)

    def forward(self, V: torch.Tensor) -> torch.Tensor:
        KQ = vn_linear(V, self.W_KQ)  # (..., 2C', 3)
        K, Q = KQ[..., : self.c_out, :], KQ[..., self.c_out :, :]
        s = (K * Q).sum(-1)  # diag(K Q^T): (..., C')
        s = self.bn(s.reshape(-1, self.c_out)).view(s.shape)
        g = torch.sigmoid(self.W_g(s))  # (..., C')
        return g.unsqueeze(-1) * K


class VNBatchNorm(nn.Module):
    """VN-BatchNorm: batch-normalise the (invariant) channel norms, keep the directions.

    V (..., C, 3) -> (..., C, 3); ``V_c -> V_c * BN(|V_c|) / |V_c|``.
    """

    def __init__(self, c: int) -> None:
        super().__init__()
        self.c = c
        self.bn = nn.BatchNorm1d(c)

    def forward(self, V: torch.Tensor) -> torch.Tensor:
        norm = V.norm(dim=-1) + EPS  # (..., C)
        bn = self.bn(norm.reshape(-1, self.c)).view(norm.shape)
        return V * (bn / norm).unsqueeze(-1)


class VNLeakyReLU(nn.Module):
    """VN-LeakyReLU (Deng et al. 2021): with a learned direction ``D = U V`` per channel,

    ``V' = V`` where ``<V, D> >= 0``, else ``V - <V, D>/|D|^2 D``; mixed as
    ``slope V + (1 - slope) V'``. V (..., C, 3) -> (..., C, 3).
    """

    def __init__(self, c: int, negative_slope: float = 0.2) -> None:
        super().__init__()
        self.U = _init_weight(c, c)
        self.negative_slope = negative_slope

    def forward(self, V: torch.Tensor) -> torch.Tensor:
        D = vn_linear(V, self.U)
        dot = (V * D).sum(-1, keepdim=True)
        d2 = (D * D).sum(-1, keepdim=True)
        trunc = torch.where(dot >= 0, V, V - dot / (d2 + EPS) * D)
        return self.negative_slope * V + (1 - self.negative_slope) * trunc


class VNLinearLeakyReLU(nn.Module):
    """VN-DGCNN edge block: VN-Linear -> VN-BatchNorm -> VN-LeakyReLU. (..., C, 3) -> (..., C', 3)."""

    def __init__(self, c_in: int, c_out: int, negative_slope: float = 0.2) -> None:
        super().__init__()
        self.linear = VNLinear(c_in, c_out)
        self.bn = VNBatchNorm(c_out)
        self.act = VNLeakyReLU(c_out, negative_slope)

    def forward(self, V: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.linear(V)))


class MixConv(nn.Module):
    """MixConv of every level at once (paper eq. mixconv):
    ``F_ij^(l) = MixConv^(l)([F_canon,ij^(l) ; 1_N a_ij^T])`` for l = 1..L, concatenated.

    The paper does not spell MixConv out; each level is DGCNN's point-wise conv block
    (Linear -> BatchNorm -> LeakyReLU). The L linear maps act on disjoint feature slices, so they
    run as one block-diagonal matrix, and the broadcast ``1_N a^T`` enters as a per-grasp bias
    ``W_a a`` instead of being materialised N times. In eval mode BatchNorm is folded into the
    matrix, leaving one small GEMM + LeakyReLU per chunk.

    ``d_point`` > 0 (``ModelConfig.point_local``): x ends with d_point more per-point numbers
    that every level reads, through ``W_p`` (sum w_l, d_point) beside the block diagonal; W_p
    starts at zero, so such a network computes what it would without them until it is trained.

    x (M, N, sum d_l + d_point) levels' aligned features, action (M, d_a) or None -> (M, N, sum w_l).
    """

    def __init__(self, dims: list[int], d_action: int, widths: tuple[int, ...], negative_slope: float = 0.2,
                 d_point: int = 0) -> None:
        super().__init__()
        self.dims, self.widths, self.d_action, self.d_point = list(dims), tuple(widths), d_action, d_point
        full = [_init_weight(w, d + d_action).detach() for d, w in zip(dims, widths)]  # nn.Linear's init
        self.W_x = nn.ParameterList(nn.Parameter(f[:, :d].contiguous()) for f, d in zip(full, dims))
        self.W_a = nn.ParameterList(nn.Parameter(f[:, d:].contiguous()) for f, d in zip(full, dims)) if d_action else None
        self.W_p = nn.Parameter(torch.zeros(sum(widths), d_point)) if d_point else None
        fan = [d + d_action for d in dims]
        self.bias = nn.Parameter(torch.cat([torch.empty(w).uniform_(-f ** -0.5, f ** -0.5) for f, w in zip(fan, widths)]))
        self.bn = nn.BatchNorm1d(sum(widths))  # per-channel, so identical to one BN per level
        self.negative_slope = negative_slope

    def _weights(self) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        W = torch.block_diag(*self.W_x)  # (sum w, sum d)
        if self.W_p is not None:  # the per-point inputs: one GEMM with the levels, not a second pass
            W = torch.cat([W, self.W_p], dim=1)
        Wa = torch.cat(list(self.W_a)) if self.W_a is not None else None  # (sum w, d_a)
        b = self.bias
        if not self.training:  # fold BN: y = (Wx + b - mu) * s + beta
            s = self.bn.weight / torch.sqrt(self.bn.running_var + self.bn.eps)
            W, b = W * s[:, None], (b - self.bn.running_mean) * s + self.bn.bias
            Wa = Wa * s[:, None] if Wa is not None else None
        return W, Wa, b

    def forward(self, x: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        W, Wa, b = self._weights()
        m = len(x)
        b = (action @ Wa.t() + b).unsqueeze(1) if Wa is not None else b.expand(m, 1, -1)  # (M, 1, sum w)
        y = torch.baddbmm(b, x, W.t().expand(m, -1, -1))  # one GEMM + bias per chunk
        if self.training:
            y = self.bn(y.reshape(-1, y.shape[-1])).view(y.shape)
            return nn.functional.leaky_relu(y, self.negative_slope)
        return nn.functional.leaky_relu_(y, self.negative_slope)
