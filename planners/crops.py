"""Where to crop: one crop centre per object (the paper's N_q local scene queries).

Three sources, in order of precedence: explicit centres, per-point instance labels (one crop at
the centroid of each instance, as the paper does with UOIS masks), or — when neither is given —
the planner's own segmentation: RANSAC removal of the table plane (constrained to be
perpendicular to ``up``) and Euclidean clustering of what is left (open3d DBSCAN), one crop at the
centroid of each cluster, largest clusters first.

"Nothing found" is an answer, not an error: the result then has K = 0 and a ``reason``.
Bad arguments raise ``ValueError`` naming the argument.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from model.pose import as_points

__all__ = ["CropCenters", "find_crop_centers", "fit_table_plane"]

#: Points within this distance (m) of the table plane count as table. 1 cm absorbs depth noise of
#: a tabletop RGB-D camera at ~1 m while keeping objects taller than ~2 cm.
PLANE_DIST = 0.01
#: A plane whose normal is within this angle of ``up`` may be the table; anything steeper is a
#: box side or a wall, not a support surface.
PLANE_MAX_TILT_DEG = 10.0
#: The table must hold at least this share of the (voxelised, so density-evened) cloud: a stray
#: horizontal slab through objects or a tilted table must not pass for it.
PLANE_MIN_FRAC = 0.1
#: Voxel size (m) before clustering: bounds DBSCAN's cost and makes centroids independent of how
#: densely the camera saw each surface.
VOXEL = 0.004
#: DBSCAN neighbourhood (m): more than 2 voxels, so one surface stays one cluster, but well below
#: the few-centimetre gaps between objects that are to be picked separately.
CLUSTER_EPS = 0.012
#: Smaller clusters are sensor speckle, not graspable objects.
MIN_CLUSTER_POINTS = 20


@dataclass
class CropCenters:
    """centers: (K, 3) float32 world frame; source: where they came from; reason: why K is 0 or
    why some were dropped (else None); timings: seconds per phase; sizes: (K,) points per crop's
    instance/cluster (explicit centres: 0); instances: (K,) the instance label each crop is centred
    on (labels source; -1 otherwise)."""

    centers: np.ndarray
    source: Literal["labels", "explicit", "clusters"]
    reason: str | None = None
    timings: dict[str, float] = field(default_factory=dict)
    sizes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    instances: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.instances is None:
            self.instances = np.full(len(self.centers), -1, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.centers)


def _unit_up(up) -> np.ndarray:
    u = np.asarray(up, dtype=np.float64)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
        raise ValueError(f"up: expected a finite non-zero 3-vector, got {np.asarray(up).tolist()}")
    return u / np.linalg.norm(u)


def fit_table_plane(
    points: np.ndarray,
    up: np.ndarray,
    rng: np.random.Generator,
    *,
    dist: float = PLANE_DIST,
    max_tilt_deg: float = PLANE_MAX_TILT_DEG,
    hypotheses: int = 256,
    min_frac: float = PLANE_MIN_FRAC,
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """RANSAC for the table: the plane with the most inliers among those whose normal is within
    ``max_tilt_deg`` of unit ``up``. Hypotheses that are too steep are discarded before counting,
    which is why this is not open3d's ``segment_plane``: that one returns the largest plane of
    any orientation (a box side in clutter) and is not seeded by our rng.

    points (N, 3) world frame -> (normal (3,) with normal . up > 0, offset d with n.p = d on the
    plane, inlier mask (N,)) or None when no admissible plane holds ``min_frac`` of the points.
    """
    n_pts = len(points)
    if n_pts < 3:
        return None
    p = points.astype(np.float64)
    idx = rng.integers(0, n_pts, size=(hypotheses, 3))
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-9
    nrm[ok] /= ln[ok, None]
    nrm *= np.sign(nrm @ up)[:, None] + (nrm @ up == 0)[:, None]
    ok &= nrm @ up >= np.cos(np.deg2rad(max_tilt_deg))
    if not ok.any():
        return None
    nrm, a = nrm[ok], a[ok]
    d = (nrm * a).sum(1)
    # Count inliers on a subsample: the argmax is what matters, and 4k points decide it as well
    # as 100k do at a fraction of the cost.
    sub = p[rng.choice(n_pts, size=min(n_pts, 4096), replace=False)]
    counts = (np.abs(sub @ nrm.T - d) <= dist).sum(0)
    best = int(np.argmax(counts))
    inl = np.abs(p @ nrm[best] - d[best]) <= dist
    if inl.sum() < max(3, min_frac * n_pts):
        return None
    # Least-squares refinement on the inliers (smallest principal axis), keeping it the "up" side.
    q = p[inl]
    mu = q.mean(0)
    _, _, vt = np.linalg.svd(q - mu, full_matrices=False)
    n = vt[-1] if vt[-1] @ up > 0 else -vt[-1]
    if n @ up < np.cos(np.deg2rad(max_tilt_deg)):
        n = nrm[best]
    d0 = float(n @ mu)
    inl = np.abs(p @ n - d0) <= dist
    if inl.sum() < max(3, min_frac * n_pts):
        return None
    return n, d0, inl


def _check_max_crops(max_crops) -> int:
    if isinstance(max_crops, bool) or not isinstance(max_crops, (int, np.integer)) or max_crops < 1:
        raise ValueError(f"max_crops: expected an integer >= 1, got {max_crops!r}")
    return int(max_crops)


def find_crop_centers(
    points,
    labels=None,
    centers=None,
    up=(0.0, 0.0, 1.0),
    crop_radius: float = 0.1,
    max_crops: int = 16,
    *,
    min_points: int = MIN_CLUSTER_POINTS,
    seed: int | None = 0,
) -> CropCenters:
    """Crop centres for a cloud.

    points: (N, 3) world frame, metres. labels: optional (N,) integer instance ids, ids < 0 are
    background. centers: optional (K, 3) explicit centres, which win over everything else.
    up: world up (table normal). crop_radius: r_c (m); a centre is only kept when at least one
    cloud point lies within it, since a crop without points cannot be encoded. max_crops: at most
    this many crops, largest instances/clusters first. min_points: instances/clusters with fewer
    points are dropped. seed: RANSAC's rng.

    Returns :class:`CropCenters` with (K, 3) float32 centres, K in [0, max_crops].
    """
    t_start = time.perf_counter()
    up_v = _unit_up(up)
    max_crops = _check_max_crops(max_crops)
    if not (isinstance(crop_radius, (int, float, np.floating)) and np.isfinite(crop_radius) and crop_radius > 0):
        raise ValueError(f"crop_radius: expected a positive finite number of metres, got {crop_radius!r}")
    if isinstance(min_points, bool) or not isinstance(min_points, (int, np.integer)) or min_points < 1:
        raise ValueError(f"min_points: expected an integer >= 1, got {min_points!r}")
    pts = as_points(points, "points", min_count=0)
    timings: dict[str, float] = {}

    def done(c: np.ndarray, source, reason, sizes) -> CropCenters:
        timings["total"] = time.perf_counter() - t_start
        c = np.asarray(c, dtype=np.float32).reshape(-1, 3)
        return CropCenters(c, source, reason, timings, np.asarray(sizes, dtype=np.int64).reshape(-1))

    if centers is not None:
        c = np.asarray(centers, dtype=np.float64)
        if c.size == 0:
            return done(np.zeros((0, 3)), "explicit", "centers: empty list given", [])
        c = as_points(c, "centers")
        if len(c) > max_crops:
            raise ValueError(f"centers: {len(c)} given, more than max_crops={max_crops}")
        return done(c, "explicit", None, np.zeros(len(c)))

    if len(pts) == 0:
        return done(np.zeros((0, 3)), "labels" if labels is not None else "clusters", "points: empty cloud", [])

    if labels is not None:
        lab = np.asarray(labels)
        if lab.ndim != 1 or len(lab) != len(pts):
            raise ValueError(f"labels: expected shape ({len(pts)},) (one id per point), got {tuple(lab.shape)}")
        if lab.dtype.kind == "f":
            if not np.all(np.isfinite(lab)) or np.any(lab != np.round(lab)):
                raise ValueError("labels: expected integer instance ids, got non-integer values")
            lab = lab.astype(np.int64)
        elif lab.dtype.kind not in "iu":
            raise ValueError(f"labels: expected integer instance ids, got dtype {lab.dtype}")
        fg = lab >= 0
        if not fg.any():
            return done(np.zeros((0, 3)), "labels", "labels: every point is background (id < 0)", [])
        ids, inv, counts = np.unique(lab[fg], return_inverse=True, return_counts=True)
        sums = np.zeros((len(ids), 3))
        np.add.at(sums, inv, pts[fg].astype(np.float64))
        cents = sums / counts[:, None]
        groups = [pts[fg][inv == i] for i in range(len(ids))]
        timings["labels"] = time.perf_counter() - t_start
        return _select(cents, counts, groups, crop_radius, max_crops, min_points, "labels", "instance", done,
                       instance_ids=ids)

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    import open3d as o3d  # deferred: 1 s import, and only this path needs it

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    vox = np.asarray(pcd.voxel_down_sample(VOXEL).points)
    timings["voxel"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    plane = fit_table_plane(vox, up_v, rng)
    if plane is not None:
        n, d, _ = plane
        # Everything at or below the table surface (plus its noise band) goes; points under the
        # table are sensor artefacts or the table's own edge.
        keep = vox @ n - d > PLANE_DIST
        objs = vox[keep]
    else:
        objs = vox
    timings["plane"] = time.perf_counter() - t0
    if len(objs) == 0:
        return done(np.zeros((0, 3)), "clusters", "no points above the table plane", [])
    t0 = time.perf_counter()
    cl = np.asarray(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(objs)).cluster_dbscan(
            eps=CLUSTER_EPS, min_points=4, print_progress=False
        )
    )
    timings["cluster"] = time.perf_counter() - t0
    ok = cl >= 0
    if not ok.any():
        return done(np.zeros((0, 3)), "clusters", "no cluster found above the table plane", [])
    ids, inv, counts = np.unique(cl[ok], return_inverse=True, return_counts=True)
    sums = np.zeros((len(ids), 3))
    np.add.at(sums, inv, objs[ok])
    groups = [objs[ok][inv == i] for i in range(len(ids))]
    reason_plane = None if plane is not None else f"no table plane found (none within {PLANE_MAX_TILT_DEG:g} deg of up holding {PLANE_MIN_FRAC:.0%} of the points)"
    res = _select(sums / counts[:, None], counts, groups, crop_radius, max_crops, min_points, "clusters", "cluster", done)
    if reason_plane:
        res.reason = reason_plane if res.reason is None else f"{res.reason}; {reason_plane}"
    return res


def _select(cents, counts, groups, crop_radius, max_crops, min_points, source, what, done,
            instance_ids=None) -> CropCenters:
    """Keep groups with >= min_points points and a point within r_c of their centroid (a
    ring-shaped object can have none), largest first, at most max_crops."""
    order = np.argsort(-counts, kind="stable")
    keep, notes = [], []
    small = int((counts < min_points).sum())
    hollow = 0
    for i in order:
        if counts[i] < min_points:
            continue
        if np.min(np.linalg.norm(groups[i] - cents[i], axis=1)) > crop_radius:
            hollow += 1
            continue
        keep.append(int(i))
    if small:
        notes.append(f"{small} {what}(s) with < {min_points} points dropped")
    if hollow:
        notes.append(f"{hollow} {what}(s) with no point within r_c={crop_radius} m of the centroid dropped")
    if len(keep) > max_crops:
        notes.append(f"{len(keep) - max_crops} smallest {what}(s) dropped (max_crops={max_crops})")
        keep = keep[:max_crops]
    reason = "; ".join(notes) if notes else None
    if not keep:
        reason = f"no {what} found" + (f": {reason}" if reason else "")
    res = done(cents[keep] if keep else np.zeros((0, 3)), source, reason, counts[keep] if keep else [])
    if instance_ids is not None:
        res.instances = np.asarray(instance_ids, dtype=np.int64)[np.asarray(keep, dtype=np.int64)]
    return res
