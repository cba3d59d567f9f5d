"""Dynamic k-nearest-neighbour graphs (one utility, used by every EdgeConv level)."""
from __future__ import annotations

import torch

__all__ = ["knn", "gather_neighbors"]


def knn(x: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k nearest neighbours of every point, the point itself included.

    x: (B, N, D) per-point features (vector features flattened to D = 3C). Distances are
    rotation invariant, so for vector features ``knn(X R^T) == knn(X)`` and the graph built at every
    level is independent of the crop's orientation. Returns (B, N, k) int64.
    """
    # -2 x.x' + |x'|^2 ranks neighbours the same as squared distance (|x|^2 is constant per row).
    inner = torch.bmm(x, x.transpose(1, 2))  # (B, N, N)
    sq = (x * x).sum(-1)  # (B, N)
    score = 2 * inner - sq[:, None, :]  # larger = nearer
    return score.topk(k, dim=-1).indices


def gather_neighbors(feat: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """feat (B, N, *F), idx (B, N, k) -> (B, N, k, *F) neighbour features."""
    b, n, k = idx.shape
    flat = (idx + torch.arange(b, device=idx.device).view(b, 1, 1) * feat.shape[1]).reshape(-1)
    out = feat.reshape(b * feat.shape[1], *feat.shape[2:]).index_select(0, flat)
    return out.view(b, n, k, *feat.shape[2:])
