"""Model configurations: EquiGQNet, the ablations (a)-(h) of the paper's Table II, and the two
external baselines, all built by one module (`model.network.build_network`).

A configuration is a frozen dataclass saved inside every checkpoint and rebuilt from it, so a
checkpoint always knows which network it holds.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Literal

__all__ = ["ModelConfig", "CONFIGS", "ALIASES", "get_config"]

Encoder = Literal["gvn", "vn", "dgcnn"]
RotFusion = Literal["canon", "global", "maf"]
TransFusion = Literal["maf", "global", "canon"]
Kind = Literal["gq", "pointnetgpd", "graspgen"]


@dataclass(frozen=True)
class ModelConfig:
    name: str = "equigqnet"
    #: "gq" = the paper's configurable grasp-quality network; the other two are external baselines.
    kind: Kind = "gq"
    #: GVN-DGCNN (paper), VN-DGCNN (ablation e) or a scalar DGCNN (ablations a-d, h).
    encoder: Encoder = "gvn"
    #: how grasp rotation meets scene features: explicit alignment F R_j ("canon"), late
    #: concatenation after pooling ("global"), or as MAF input ("maf", ablation h).
    rot_fusion: RotFusion = "canon"
    #: how grasp translation meets scene features: MAF (paper), late ("global") or by shifting
    #: the crop into the grasp frame before encoding ("canon", ablation d).
    trans_fusion: TransFusion = "maf"
    #: crop radius r_c in metres (paper 0.1 m).
    crop_radius: float = 0.1
    #: points per crop after FPS / resampling (paper 1,024).
    n_points: int = 1024
    #: metres: points closer than this to the support plane are left out of a crop (0: kept, the
    #: paper's crops). The table fills ~2/3 of a 10 cm crop around a tabletop object after FPS;
    #: the planner's own table test covers what the network would learn from it.
    support_band: float = 0.0
    #: neighbours of the dynamic kNN graph (paper k = 20).
    k: int = 20
    #: retained equivariant channels per level; paper: one per level, 4 levels.
    equiv_widths: tuple[int, ...] = (1, 1, 1, 1)
    #: propagated vector widths between levels (paper [10, 10, 21]); len = levels - 1.
    prop_widths: tuple[int, ...] = (10, 10, 21)
    #: MixConv output widths per level (paper [30, 30, 63, 126]).
    maf_widths: tuple[int, ...] = (30, 30, 63, 126)
    #: point-wise projection before max+mean pooling (paper 512).
    proj_dim: int = 512
    #: MAF pools each grasp over only the ``pool_k`` crop points nearest its closing-region centre
    #: (model/fusion.py ``closing_neighbours``); 0: over all N points, the paper. The projection
    #: is 97 % of the per-grasp FLOPs, so K = N/4 cuts scoring ~4x; a deviation (issue 17), and
    #: the planner's admissibility tests already see the whole hand against the whole cloud.
    pool_k: int = 0
    #: which K points ``pool_k`` keeps: "sphere", the K nearest the closing-region centre by
    #: Euclidean distance; "hand", the K nearest by distance in the grasp frame scaled by
    #: ``gpd_region``'s half-extents, the box the light PointNetGPD reads (fingers included). At
    #: K = 64 of 512 on v2 val's collision-free grasps: 66 % ("sphere") and 75 % ("hand") of the 64
    #: lie in that box (clients/replay/RESULTS.md Z; "hand" trained did not pick better).
    pool_metric: str = "sphere"
    #: hidden units of a residual point-wise layer after MixConv, ``x + W_2 LeakyReLU(W_1 x)``
    #: (model/fusion.py); 0: none, the paper. MixConv is one block-diagonal layer per level, so
    #: without it each point's feature is a one-layer function of its levels taken apart
    #: (clients/replay/RESULTS.md X); a deviation that costs 2 x hidden x sum(maf_widths) MACs per point.
    point_hidden: int = 0
    #: MAF also reads each pooled point's coordinates in the grasp frame, ``R_j^T (p - t_j) / r_c``
    #: (model/fusion.py ``grasp_frame_points``), through one more block of MixConv's matrix that
    #: starts at zero. Without it a point's position relative to the fingers reaches MAF only
    #: through its GVN features plus the per-grasp ``a_ij``; the light PointNetGPD reads exactly
    #: these coordinates (clients/replay/RESULTS.md Z). A deviation; needs ``pool_k`` (the cache
    #: then holds the crop points). 3 x sum(maf_widths) MACs per point.
    point_local: bool = False
    #: MLP head widths (paper 512-256), followed by the 2 logits (q, c).
    head_widths: tuple[int, ...] = (512, 256)
    #: negative slope of the scalar LeakyReLUs (DGCNN's choice).
    leaky_slope: float = 0.2
    #: PointNetGPD-style baseline: closing-region box in the grasp frame, metres
    #: (x = closing axis +-, y +-, z from, z to) and the fixed number of region points.
    gpd_region: tuple[float, float, float, float] = (0.055, 0.025, -0.07, 0.01)
    gpd_points: int = 256
    #: PointNetGPD as published (Liang et al. 2019, ``PointNetCls``): a learned 3x3 input transform
    #: (T-Net: 64-128-1024 conv, 512-256 FC), BN without ReLU on the last point-wise layer, and no
    #: in-region-fraction input to the head. False: the light PointNetGPD-style variant.
    gpd_published: bool = False
    #: PointNet widths (PointNetGPD encoder and the GraspGen-style object embedding).
    pointnet_widths: tuple[int, ...] = (64, 128, 256)
    #: the initial learning rate the paper used for this model (GraspGen: 1e-4 for stability).
    lr: float = 1e-3
    description: str = "EquiGQNet: canon. rotation + MAF translation, GVN-DGCNN, shared encoding"

    def __post_init__(self) -> None:
        levels = len(self.equiv_widths)
        if levels < 1:
            raise ValueError("equiv_widths: need at least one level")
        if len(self.prop_widths) != levels - 1:
            raise ValueError(f"prop_widths: expected {levels - 1} values (levels - 1), got {len(self.prop_widths)}")
        if len(self.maf_widths) != levels:
            raise ValueError(f"maf_widths: expected {levels} values (one per level), got {len(self.maf_widths)}")
        if self.crop_radius <= 0 or self.n_points < 1 or self.k < 1:
            raise ValueError("crop_radius, n_points and k must be positive")
        if not (0.0 <= self.support_band <= 0.05):
            raise ValueError(f"support_band: expected metres in [0, 0.05], got {self.support_band!r}")
        if not (0 <= self.pool_k <= self.n_points):
            raise ValueError(f"pool_k: expected 0 (all points) to n_points={self.n_points}, got {self.pool_k!r}")
        if self.pool_k and not (self.kind == "gq" and self.trans_fusion == "maf"):
            raise ValueError("pool_k: only MAF pools per grasp (kind 'gq' with trans_fusion 'maf')")
        if self.pool_metric not in ("sphere", "hand"):
            raise ValueError(f"pool_metric: expected 'sphere' or 'hand', got {self.pool_metric!r}")
        if self.pool_metric != "sphere" and not self.pool_k:
            raise ValueError("pool_metric: 'hand' chooses pool_k's points; it needs pool_k > 0")
        if self.point_hidden < 0 or (self.point_hidden and self.kind != "gq"):
            raise ValueError(f"point_hidden: expected 0 or, on an EquiGQNet-family model (kind 'gq'), "
                             f"a positive width; got {self.point_hidden!r} for kind {self.kind!r}")
        if self.point_local and not (self.kind == "gq" and self.pool_k):
            raise ValueError("point_local: MAF reads the pooled points' grasp-frame coordinates; it needs an "
                             f"EquiGQNet-family model (kind 'gq') with pool_k > 0, got kind {self.kind!r}, "
                             f"pool_k={self.pool_k}")
        if self.k > self.n_points:
            raise ValueError(f"k: {self.k} neighbours need at least as many points (n_points={self.n_points})")

    @property
    def equivariant(self) -> bool:
        return self.kind == "gq" and self.encoder in ("gvn", "vn")

    @property
    def shared_encoding(self) -> bool:
        """True when one encoding per crop serves every grasp (no per-candidate re-encode)."""
        if self.kind == "pointnetgpd":
            return False
        if self.kind == "graspgen":
            return True
        if self.trans_fusion == "canon":
            return False
        if self.rot_fusion == "canon":
            return self.equivariant
        return True

    #: fields that change what the weights compute but not which weights there are: a checkpoint
    #: of one can start (fine-tune) a run of the other
    WEIGHT_NEUTRAL = ("name", "description", "pool_k", "pool_metric")

    def same_parameters(self, other: "ModelConfig") -> bool:
        """True when ``other`` builds the same parameter tensors with the same meaning at start."""
        a, b = self.to_dict(), other.to_dict()
        return all(a[k] == b[k] for k in a if k not in self.WEIGHT_NEUTRAL)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"config: unknown fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


_DGCNN = dict(encoder="dgcnn")
CONFIGS: dict[str, ModelConfig] = {
    c.name: c
    for c in [
        ModelConfig(),
        ModelConfig(name="a_global_dgcnn", rot_fusion="global", trans_fusion="global", **_DGCNN,
                    description="(a) global rotation + global translation, DGCNN, shared encoding"),
        ModelConfig(name="b_canon_global_dgcnn", rot_fusion="canon", trans_fusion="global", **_DGCNN,
                    description="(b) canon. rotation + global translation, DGCNN, re-encode per candidate"),
        ModelConfig(name="early_fusion_c", rot_fusion="canon", trans_fusion="maf", **_DGCNN,
                    description="(c) canon. rotation + MAF translation, DGCNN, re-encode per candidate (early fusion)"),
        ModelConfig(name="d_canon_canon_dgcnn", rot_fusion="canon", trans_fusion="canon", **_DGCNN,
                    description="(d) canon. rotation + canon. translation, DGCNN, re-encode per candidate"),
        ModelConfig(name="e_vn_dgcnn", encoder="vn",
                    description="(e) canon. rotation + MAF translation, VN-DGCNN, shared encoding"),
        ModelConfig(name="f_global_gvn", rot_fusion="global", trans_fusion="global",
                    description="(f) global rotation + global translation, GVN-DGCNN, shared encoding"),
        ModelConfig(name="g_canon_global_gvn", rot_fusion="canon", trans_fusion="global",
                    description="(g) canon. rotation + global translation, GVN-DGCNN, shared encoding"),
        ModelConfig(name="h_rotmaf_dgcnn", rot_fusion="maf", trans_fusion="maf", **_DGCNN,
                    description="(h) MAF rotation (9-D pose) + MAF translation, DGCNN, shared encoding"),
        ModelConfig(name="pointnetgpd_light", kind="pointnetgpd", encoder="dgcnn",
                    description="PointNetGPD-style (light) early fusion: PointNet 64-128-256 on 256 points in "
                                "the gripper closing region"),
        # Liang et al. 2019 as released (PointNetGPD/main_1v.py: grasp_points_num=750, PointNetCls k=2;
        # model/pointnet.py: T-Net + conv 64-128-1024 + FC 512-256): see CONVENTIONS.md "Model names".
        # Liang et al. take the closing-region points from the whole cloud; 2,048 crop points (v2
        # crops: median 2,899 raw points) keep the region from being mostly repeats of a few points.
        ModelConfig(name="pointnetgpd_published", kind="pointnetgpd", encoder="dgcnn", gpd_published=True,
                    n_points=2048, gpd_points=750, pointnet_widths=(64, 128, 1024), head_widths=(512, 256),
                    description="PointNetGPD as published (Liang et al. 2019): T-Net + PointNet 64-128-1024 "
                                "on 750 closing-region points, FC 512-256"),
        ModelConfig(name="graspgen", kind="graspgen", encoder="dgcnn", lr=1e-4,
                    description="GraspGen-style late-fusion discriminator: shared PointNet object embedding + pose MLP"),
    ]
}
ALIASES = {"a": "a_global_dgcnn", "b": "b_canon_global_dgcnn", "c": "early_fusion_c", "d": "d_canon_canon_dgcnn",
           "e": "e_vn_dgcnn", "f": "f_global_gvn", "g": "g_canon_global_gvn", "h": "h_rotmaf_dgcnn",
           "late_fusion": "graspgen", "early_fusion": "early_fusion_c",
           # the light model's name until the published architecture joined it (old commands, old runs)
           "pointnetgpd": "pointnetgpd_light"}


def get_config(name: str | ModelConfig, **overrides) -> ModelConfig:
    """A named configuration (or alias), optionally with fields overridden (e.g. ``n_points=256``)."""
    if isinstance(name, ModelConfig):
        return replace(name, **overrides) if overrides else name
    key = ALIASES.get(name, name)
    if key not in CONFIGS:
        raise ValueError(f"config: unknown model {name!r}; choose from {sorted(CONFIGS) + sorted(ALIASES)}")
    return replace(CONFIGS[key], **overrides) if overrides else CONFIGS[key]
