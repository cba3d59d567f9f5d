"""Point-cloud crops (paper eq. 1): ``P_bar_i = {p_n - c_i : ||p_n - c_i|| <= r_c}``, resampled to a
fixed size.

Resampling is deterministic and independent of the cloud's orientation: farthest point sampling
(open3d) starting from the first in-radius point in input order when the crop is larger, and
every point once plus a seeded draw with replacement when it is smaller. Both depend only on
distances and on the input order, which a rigid motion of the cloud does not change.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

from model.pose import as_points

__all__ = ["crop_sphere", "resample", "make_crops", "above_support"]


def crop_sphere(points: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """(N, 3) world points -> (n, 3) centred points within ``radius`` of ``center`` (input order kept)."""
    d = points - center
    return d[np.einsum("ij,ij->i", d, d) <= radius * radius]


def resample(crop: np.ndarray, n_out: int) -> np.ndarray:
    """(n, 3) -> (n_out, 3): FPS when n > n_out, all points + draws with replacement when n < n_out."""
    n = len(crop)
    if n == 0:
        raise ValueError("crop: no points to resample")
    if n == n_out:
        return crop.astype(np.float32, copy=True)
    if n > n_out:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(crop.astype(np.float64)))
        return np.asarray(pc.farthest_point_down_sample(n_out, start_index=0).points, dtype=np.float32)
    extra = np.random.default_rng(n).integers(0, n, size=n_out - n)  # seeded by n: deterministic
    return np.concatenate([crop, crop[extra]]).astype(np.float32)


def above_support(points: np.ndarray, plane, band: float) -> np.ndarray:
    """(N,) bool: the points at least ``band`` m above the support plane ``[nx, ny, nz, d]``
    (``n . p = d`` on the surface, unit n pointing up; ``planners.scene``'s convention)."""
    p = np.asarray(plane, dtype=np.float64).reshape(-1)
    if p.shape != (4,) or not np.all(np.isfinite(p)) or abs(np.linalg.norm(p[:3]) - 1.0) > 1e-3:
        raise ValueError(f"plane: expected [nx, ny, nz, d] with a unit normal, got {np.asarray(plane).tolist()!r}")
    return points.astype(np.float64) @ p[:3] - p[3] >= band


def make_crops(points, centers, radius: float, n_out: int, *, plane=None, support_band: float = 0.0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crop and resample around every centre.

    points (N, 3), centers (K, 3) in the world frame -> (crops (K, n_out, 3) centred float32,
    centers (K, 3) float32, n_raw (K,) int64 points within r_c before resampling).
    ``support_band`` > 0 with a ``plane``: points within that many metres of the plane are left
    out (``ModelConfig.support_band``); a crop with nothing else in r_c (an object flatter than
    the band) keeps them, so it is never empty for that reason.
    Raises ValueError naming ``centers[k]`` when a crop is empty.
    """
    pts = as_points(points, "points")
    ctr = as_points(centers, "centers")
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"crop_radius: must be positive, got {radius}")
    if not (np.isfinite(support_band) and support_band >= 0):
        raise ValueError(f"support_band: expected metres >= 0, got {support_band!r}")
    lifted = pts[above_support(pts, plane, support_band)] if support_band > 0 and plane is not None else pts
    crops, n_raw = [], []
    for k, c in enumerate(ctr):
        local = crop_sphere(lifted, c, radius)
        if len(local) == 0 and lifted is not pts:
            local = crop_sphere(pts, c, radius)
        if len(local) == 0:
            raise ValueError(f"centers[{k}]: no points within r_c = {radius} m of {c.tolist()} (empty crop)")
        crops.append(resample(local, n_out))
        n_raw.append(len(local))
    return np.stack(crops), ctr, np.asarray(n_raw, dtype=np.int64)
