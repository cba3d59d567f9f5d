"""The grasp-quality networks. Every network offers the same three calls:

* ``encode(points)``: (K, N, 3) centred crops -> per-crop cache (list of tensors; empty when the
  model cannot share an encoding across grasps);
* ``forward_cached(cache, R, t_rel)``: cache already gathered per grasp (leading dim M), grasp
  rotations R (M, 3, 3) and ``t_rel = t - c`` (M, 3) -> (M, 2) logits (q, c);
* ``forward_points(points, R, t_rel)``: the early-fusion computation -- transform each grasp's crop
  (M, N, 3) into the grasp frame and encode it again -> (M, 2) logits.

Coordinates enter divided by r_c (a uniform scale keeps every equivariance and puts inputs in
[-1, 1]).
"""
from __future__ import annotations

import torch
from torch import nn

from model.config import ModelConfig
from model.encoder import build_encoder
from model.fusion import (MidLevelActionFusion, QualityHead, align_features, aligned_translation, closing_neighbours,
                          grasp_frame_points, pose9d)

__all__ = ["GraspQualityNet", "PointNetGPDNet", "GraspGenNet", "PointNet", "build_network"]


class GraspQualityNet(nn.Module):
    """EquiGQNet and the ablations (a)-(h): encoder x rotation fusion x translation fusion."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = build_encoder(cfg)
        dims = [3 * c for c in cfg.equiv_widths]
        mid, late = self._pose_inputs(torch.eye(3)[None], torch.zeros(1, 3))  # widths follow the config
        self.d_action, self.d_late = mid.shape[-1], late.shape[-1]
        self.maf = MidLevelActionFusion(dims, self.d_action, cfg.maf_widths, cfg.proj_dim, cfg.leaky_slope,
                                        point_hidden=cfg.point_hidden, d_point=3 if cfg.point_local else 0)
        self.head = QualityHead(2 * cfg.proj_dim + self.d_late, cfg.head_widths, cfg.leaky_slope)
        #: the largest activation per grasp on the shared path (the N x proj projection): sizes chunks
        self.floats_per_grasp = (cfg.pool_k or cfg.n_points) * cfg.proj_dim

    def _pose_inputs(self, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Split the grasp pose into what enters before pooling (MAF, broadcast per point) and what
        is concatenated after pooling (late fusion), per the config's fusion choices. Both (M, D),
        D possibly 0. t = (t_j - c_i) / r_c."""
        cfg = self.cfg
        rot6 = torch.cat([R[:, :, 0], R[:, :, 1]], dim=-1)
        trans = aligned_translation(R, t) if cfg.rot_fusion == "canon" else t  # a_ij, or t in crop axes
        mid, late = [], []
        if cfg.rot_fusion == "maf":
            mid.append(rot6)
        elif cfg.rot_fusion == "global":
            late.append(rot6)
        if cfg.trans_fusion == "maf":
            mid.append(trans)
        elif cfg.trans_fusion == "global":
            late.append(trans)
        empty = t.new_zeros(len(t), 0)
        return (torch.cat(mid, -1) if mid else empty), (torch.cat(late, -1) if late else empty)

    # -- shared computation ---------------------------------------------------------------------
    def encode(self, points: torch.Tensor) -> list[torch.Tensor]:
        """(K, N, 3) centred crops in metres -> L retained features (K, N, C_equiv, 3) (or (K, N, 3C)),
        and the crop points themselves when MAF pools over each grasp's neighbours (``pool_k``)."""
        if not self.cfg.shared_encoding:
            return []
        return [self._encode_all(points)] + ([points] if self.cfg.pool_k else [])

    def _fuse(self, feats: torch.Tensor, R: torch.Tensor, t_rel: torch.Tensor, canonical: bool,
              points: torch.Tensor | None = None) -> torch.Tensor:
        """feats: every level's retained features concatenated along channels, per grasp:
        (M, N, C, 3) vector or (M, N, D) scalar. ``canonical``: already in the grasp frame.
        points (M, N, 3): the crop points in crop axes, in feats' order (needed with ``pool_k``)."""
        cfg = self.cfg
        if cfg.pool_k and cfg.pool_k < feats.shape[1]:
            if points is None:
                raise RuntimeError("pool_k: the crop points must come with the features (encode's cache)")
            # before alignment and MixConv: every later per-grasp step runs on k points, not N
            idx = closing_neighbours(points, R, t_rel, cfg.pool_k,
                                     box=cfg.gpd_region if cfg.pool_metric == "hand" else None)
            feats = torch.take_along_dim(feats, idx.view(*idx.shape, *(1,) * (feats.dim() - 2)), dim=1)
            if cfg.point_local:
                points = torch.take_along_dim(points, idx.unsqueeze(-1), dim=1)
        if cfg.rot_fusion == "canon" and not canonical:
            if not cfg.equivariant:
                raise RuntimeError("aligning cached features to the grasp frame needs an equivariant encoder")
            feats = align_features(feats, R)
        mid, late = self._pose_inputs(R, t_rel / cfg.crop_radius)
        x = feats.flatten(2)
        if cfg.point_local:
            if points is None:
                raise RuntimeError("point_local: the crop points must come with the features (encode's cache)")
            local = grasp_frame_points(points.float(), R.float(), t_rel.float()) / cfg.crop_radius
            x = torch.cat([x, local.to(x.dtype)], dim=-1)
        h = self.maf(x, mid if self.d_action else None)  # (M, 2 proj)
        if self.d_late:
            h = torch.cat([h, late], dim=-1)
        return self.head(h)

    def forward_cached(self, cache: list[torch.Tensor], R: torch.Tensor, t_rel: torch.Tensor) -> torch.Tensor:
        return self._fuse(cache[0], R, t_rel, canonical=False, points=cache[1] if len(cache) > 1 else None)

    def forward_points(self, points: torch.Tensor, R: torch.Tensor, t_rel: torch.Tensor) -> torch.Tensor:
        """Re-encode each grasp's crop in its own frame: rows ``p_bar R_j`` (= R_j^T p_bar), plus
        ``a_ij`` when translation is canonicalised too (ablation d). points (M, N, 3)."""
        cfg = self.cfg
        if cfg.rot_fusion != "canon":
            return self._fuse(self._encode_all(points), R, t_rel, canonical=False, points=points)
        x = torch.matmul(points, R)  # (M, N, 3): crop rotated into the grasp frame
        if cfg.trans_fusion == "canon":
            x = x + aligned_translation(R, t_rel).unsqueeze(1)
        return self._fuse(self._encode_all(x), R, t_rel, canonical=True, points=points)

    def _encode_all(self, points: torch.Tensor) -> torch.Tensor:
        return torch.cat(self.encoder(points / self.cfg.crop_radius), dim=-2 if self.cfg.equivariant else -1)


class PointNet(nn.Module):
    """Shared point-wise MLP (Linear-BN-ReLU) + max pool: (M, N, 3) -> (M, widths[-1]).
    ``last_relu=False``: PointNet's own choice of BN without ReLU on the last layer, before pooling."""

    def __init__(self, widths: tuple[int, ...], last_relu: bool = True) -> None:
        super().__init__()
        self.layers = nn.ModuleList()
        self.bns = nn.ModuleList()
        self.last_relu = last_relu
        d = 3
        for w in widths:
            self.layers.append(nn.Linear(d, w))
            self.bns.append(nn.BatchNorm1d(w))
            d = w

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.layers) - 1
        for i, (lin, bn) in enumerate(zip(self.layers, self.bns)):
            y = lin(x)
            x = bn(y.reshape(-1, y.shape[-1])).view(y.shape)
            if i < last or self.last_relu:
                x = torch.relu(x)
        # max, not amax: its backward scatters into the maxima's indices instead of building
        # several (M, N, C) tie masks (~1.8x faster at PointNetGPD's 750 x 1,024)
        return x.max(dim=1).values


class InputTransform(nn.Module):
    """PointNet's T-Net: a 3x3 matrix ``A = I + f(P)`` predicted from the points, applied as
    ``P A`` (rows). f: point-wise 64-128-1024, max pool, FC 512-256-9 (BN + ReLU between)."""

    def __init__(self) -> None:
        super().__init__()
        self.points = PointNet((64, 128, 1024))
        self.fc = nn.Sequential(nn.Linear(1024, 512), nn.BatchNorm1d(512), nn.ReLU(),
                                nn.Linear(512, 256), nn.BatchNorm1d(256), nn.ReLU(), nn.Linear(256, 9))
        # Start at the identity, as the published T-Net effectively does (zero-mean output + I).
        nn.init.zeros_(self.fc[-1].weight)
        nn.init.zeros_(self.fc[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        A = self.fc(self.points(x)).view(-1, 3, 3) + torch.eye(3, device=x.device, dtype=x.dtype)
        return torch.bmm(x, A)


class PointNetGPDNet(nn.Module):
    """PointNetGPD early fusion (Liang et al. 2019): the crop points inside the gripper's closing
    region, expressed in the grasp frame, encoded by a PointNet for every candidate. Two variants
    (``cfg.gpd_published``): the published ``PointNetCls`` (T-Net, 64-128-1024, BN-ReLU classifier)
    and the light one (64-128-256, in-region fraction appended, LeakyReLU head)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        pub = cfg.gpd_published
        self.stn = InputTransform() if pub else None
        self.pointnet = PointNet(cfg.pointnet_widths, last_relu=not pub)
        # published: PointNetCls's classifier, its k = 2 classes replaced by our (q, c) logits
        self.head = QualityHead(cfg.pointnet_widths[-1] + (0 if pub else 1), cfg.head_widths, cfg.leaky_slope,
                                pointnet_cls=pub)

    def encode(self, points: torch.Tensor) -> list[torch.Tensor]:
        return []

    def closing_region(self, points: torch.Tensor, R: torch.Tensor, t_rel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Crop points (M, N, 3) -> (M, gpd_points, 3) grasp-frame points inside the closing-region
        box (deterministic: in-region points in crop order, repeated cyclically) and the in-region
        fraction (M,). A region with no points gives zeros and fraction 0."""
        cfg = self.cfg
        hx, hy, z0, z1 = cfg.gpd_region
        p = torch.matmul(points - t_rel.unsqueeze(1), R)  # (M, N, 3) rows: R^T (p - t)
        inside = (p[..., 0].abs() <= hx) & (p[..., 1].abs() <= hy) & (p[..., 2] >= z0) & (p[..., 2] <= z1)
        n_in = inside.sum(1)  # (M,)
        order = torch.argsort((~inside).to(torch.int8), dim=1, stable=True)  # in-region first
        j = torch.arange(cfg.gpd_points, device=points.device).unsqueeze(0) % n_in.clamp(min=1).unsqueeze(1)
        sel = torch.gather(order, 1, j)
        region = torch.gather(p, 1, sel.unsqueeze(-1).expand(-1, -1, 3))
        region = region * (n_in > 0).to(p.dtype).view(-1, 1, 1)
        return region, n_in.to(p.dtype) / points.shape[1]

    def forward_points(self, points: torch.Tensor, R: torch.Tensor, t_rel: torch.Tensor) -> torch.Tensor:
        region, frac = self.closing_region(points, R, t_rel)
        x = region / self.cfg.crop_radius
        if self.stn is not None:
            return self.head(self.pointnet(self.stn(x)))
        return self.head(torch.cat([self.pointnet(x), frac.unsqueeze(-1)], dim=-1))

    def forward_cached(self, cache, R, t_rel):  # pragma: no cover - never shared
        raise RuntimeError("PointNetGPD re-encodes every candidate; use forward_points")


class GraspGenNet(nn.Module):
    """GraspGen-style late-fusion discriminator (Murali et al. 2025): one shared object embedding
    of the crop (PointNet, max-pooled) concatenated with an MLP embedding of the 9-D pose."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.pointnet = PointNet(cfg.pointnet_widths)
        d = cfg.pointnet_widths[-1]
        self.pose_mlp = nn.Sequential(nn.Linear(9, 128), nn.LeakyReLU(cfg.leaky_slope), nn.Linear(128, d))
        self.head = QualityHead(2 * d, cfg.head_widths, cfg.leaky_slope)
        self.floats_per_grasp = 2 * d + sum(cfg.head_widths)

    def encode(self, points: torch.Tensor) -> list[torch.Tensor]:
        return [self.pointnet(points / self.cfg.crop_radius)]  # (K, D)

    def forward_cached(self, cache: list[torch.Tensor], R: torch.Tensor, t_rel: torch.Tensor) -> torch.Tensor:
        pose = self.pose_mlp(pose9d(R, t_rel / self.cfg.crop_radius))
        return self.head(torch.cat([cache[0], pose], dim=-1))

    def forward_points(self, points: torch.Tensor, R: torch.Tensor, t_rel: torch.Tensor) -> torch.Tensor:
        return self.forward_cached(self.encode(points), R, t_rel)


def build_network(cfg: ModelConfig) -> nn.Module:
    if cfg.kind == "pointnetgpd":
        return PointNetGPDNet(cfg)
    if cfg.kind == "graspgen":
        return GraspGenNet(cfg)
    return GraspQualityNet(cfg)
