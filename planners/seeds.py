"""Seed sampler: antipodal, top-down grasp candidates from a crop's points.

The point-cloud analogue of Dex-Net 2.0's image antipodal sampler (which pairs depth edges with
opposite gradients across an in-image grasp axis): pairs of crop points (p_i, p_j) whose
normals both lie within the friction cone of the line between them, at most the gripper's
0.08 m opening apart, with that line near-horizontal w.r.t. ``up`` so that a hand coming straight
down (approach z = -up) can close on it. The TCP is the contact midpoint, the closing axis x the
pair direction projected onto the table plane. Like the paper, orientations are then perturbed by
local axis-angle noise (15 deg per axis) because the sampler only produces top-down grasps.

Normals come from open3d (PCA over a hybrid radius/kNN neighbourhood); their sign is ambiguous
in a single view, so the cone test uses |n . d|.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.pose import as_points
from planners.hand import MAX_OPENING

__all__ = ["Seeds", "sample_seeds", "axis_angle_to_matrix", "perturb_rotations", "estimate_normals",
           "MAX_OPENING", "FRICTION_COEF", "SAMPLERS", "draw_seeds"]

#: Dex-Net 2.0's friction coefficient for its antipodality test (cone half-angle atan(0.5) = 26.6 deg).
FRICTION_COEF = 0.5
#: Contacts closer than this are one surface sampled twice (FPS + resampling with replacement
#: duplicates points of small crops), not a graspable pair.
MIN_OPENING = 0.004
#: How far the contact line may leave the table plane and still be grasped top-down; 20 deg
#: lets slanted faces through without admitting near-vertical pairs (a top and a bottom face).
MAX_AXIS_TILT_DEG = 20.0
#: Normal estimation neighbourhood: 1,024 FPS points over a 0.1 m ball are ~5-8 mm apart, so
#: 2 cm spans a few rings of neighbours on one face.
NORMAL_RADIUS = 0.02
NORMAL_MAX_NN = 30


@dataclass
class Seeds:
    """rotations (K, n, 3, 3) and translations (K, n, 3): ``T_world_grasp`` seeds per crop, world
    frame; widths (K, n): contact distance of the antipodal pair (m), NaN for fallback seeds;
    antipodal_pairs (K,): admissible pairs found per crop; reason: which crops fell back, or None."""

    rotations: np.ndarray
    translations: np.ndarray
    widths: np.ndarray
    antipodal_pairs: np.ndarray
    reason: str | None = None


def axis_angle_to_matrix(w: np.ndarray) -> np.ndarray:
    """(M, 3) axis-angle vectors (rad) -> (M, 3, 3) rotations (Rodrigues; exact near 0)."""
    w = np.asarray(w, dtype=np.float64).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-8
    # sin(th)/th and (1-cos th)/th^2 with their Taylor limits where th ~ 0.
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th) / np.where(small, 1.0, th))
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th) ** 2)
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def perturb_rotations(R: np.ndarray, sigma_rad: float, rng: np.random.Generator) -> np.ndarray:
    """R @ exp([w]x) with w ~ N(0, sigma^2 I): noise in the grasp's own (local) frame, so the
    per-axis sigma means tilt about the closing axis, tilt about y, and yaw about the approach."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    if sigma_rad == 0:
        return flat.reshape(R.shape).copy()
    dR = axis_angle_to_matrix(rng.normal(scale=sigma_rad, size=(len(flat), 3)))
    return (flat @ dR).reshape(R.shape)


def estimate_normals(points: np.ndarray) -> np.ndarray:
    """(P, 3) -> (P, 3) unit normals (sign arbitrary) by open3d's PCA over a hybrid neighbourhood."""
    import open3d as o3d  # deferred: 1 s import

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS, max_nn=NORMAL_MAX_NN))
    return np.asarray(pcd.normals)


def antipodal_pairs(
    points: np.ndarray,
    normals: np.ndarray,
    up: np.ndarray,
    *,
    max_width: float = MAX_OPENING,
    friction_coef: float = FRICTION_COEF,
    max_axis_tilt_deg: float = MAX_AXIS_TILT_DEG,
) -> tuple[np.ndarray, np.ndarray]:
    """All antipodal, near-horizontal pairs (i < j) of one crop: returns (i (E,), j (E,)).

    points, normals (P, 3) world frame; up unit (3,). O(P^2) memory, which for P = 1,024 is 12 MB
    in float32 and faster than a KD-tree query plus the per-pair test.
    """
    p = points.astype(np.float32)
    n = normals.astype(np.float32)
    diff = p[None, :, :] - p[:, None, :]  # (P, P, 3), d_ij = p_j - p_i
    dist = np.linalg.norm(diff, axis=2)
    iu, ju = np.triu_indices(len(p), k=1)
    dd, dv = dist[iu, ju], diff[iu, ju]
    ok = (dd > MIN_OPENING) & (dd <= max_width)
    iu, ju, dd, dv = iu[ok], ju[ok], dd[ok], dv[ok]
    d = dv / dd[:, None]
    cos_cone = np.float32(1.0 / np.sqrt(1.0 + friction_coef**2))
    ok = (np.abs((n[iu] * d).sum(1)) >= cos_cone) & (np.abs((n[ju] * d).sum(1)) >= cos_cone)
    ok &= np.abs(d @ up.astype(np.float32)) <= np.sin(np.deg2rad(max_axis_tilt_deg))
    return iu[ok], ju[ok]


def top_down_frames(x_dirs: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(M, 3) closing directions -> (M, 3, 3) rotations with z = -up and x = the direction
    projected onto the plane perpendicular to up (columns [x, z cross x, z])."""
    z = -up
    x = x_dirs - (x_dirs @ up)[:, None] * up
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    y = np.cross(np.broadcast_to(z, x.shape), x)
    return np.stack([x, y, np.broadcast_to(z, x.shape)], axis=-1)


def _perp(up: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - (a @ up) * up
    return e1 / np.linalg.norm(e1)


def sample_seeds(
    crop_points,
    *,
    n: int = 256,
    up=(0.0, 0.0, 1.0),
    noise_deg: float = 15.0,
    rng: np.random.Generator | None = None,
    seed: int | None = 0,
    max_width: float = MAX_OPENING,
    friction_coef: float = FRICTION_COEF,
) -> Seeds:
    """``n`` antipodal top-down seeds per crop, orientation-perturbed.

    crop_points: (K, P, 3) or a list of K (P_k, 3) arrays of crop points in the WORLD frame (for
    encoded crops: ``enc.points + enc.centers[:, None]``). Pairs are drawn uniformly among all
    admissible pairs, with replacement only when a crop has fewer than ``n``. A crop with no
    admissible pair falls back to approach-based top-down seeds (TCP at a random crop point,
    random yaw; width NaN) so that CEM still has somewhere to start; ``reason`` names such crops.
    rng wins over seed when both are given.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected an integer >= 1, got {n!r}")
    if not (np.isfinite(noise_deg) and 0 <= noise_deg <= 90):
        raise ValueError(f"noise_deg: expected a standard deviation in [0, 90] degrees, got {noise_deg!r}")
    if not (np.isfinite(max_width) and MIN_OPENING < max_width <= 1.0):
        raise ValueError(f"max_width: expected metres in ({MIN_OPENING}, 1.0], got {max_width!r}")
    if not (np.isfinite(friction_coef) and friction_coef > 0):
        raise ValueError(f"friction_coef: expected a positive number, got {friction_coef!r}")
    u = np.asarray(up, dtype=np.float64)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
        raise ValueError(f"up: expected a finite non-zero 3-vector, got {np.asarray(up).tolist()}")
    u = u / np.linalg.norm(u)
    if isinstance(crop_points, np.ndarray) and crop_points.ndim == 3:
        crops = list(crop_points)
    elif isinstance(crop_points, (list, tuple)):
        crops = list(crop_points)
    else:
        raise ValueError(f"crop_points: expected (K, P, 3) or a list of (P, 3) arrays, got {type(crop_points).__name__} "
                         f"of shape {np.shape(crop_points)}")
    rng = rng if rng is not None else np.random.default_rng(seed)
    K = len(crops)
    R = np.zeros((K, n, 3, 3))
    t = np.zeros((K, n, 3))
    w = np.full((K, n), np.nan)
    counts = np.zeros(K, dtype=np.int64)
    fallback = []
    for k, cp in enumerate(crops):
        p = as_points(cp, f"crop_points[{k}]", min_count=1).astype(np.float64)
        nrm = estimate_normals(p) if len(p) >= 3 else np.tile(u, (len(p), 1))
        i, j = antipodal_pairs(p, nrm, u, max_width=max_width, friction_coef=friction_coef)
        counts[k] = len(i)
        if len(i):
            pick = rng.choice(len(i), size=n, replace=len(i) < n)
            pi, pj = p[i[pick]], p[j[pick]]
            R[k] = top_down_frames(pj - pi, u)
            t[k] = 0.5 * (pi + pj)
            w[k] = np.linalg.norm(pj - pi, axis=1)
        else:
            fallback.append(k)
            yaw = rng.uniform(0, 2 * np.pi, size=n)
            e1 = _perp(u)
            e2 = np.cross(u, e1)
            R[k] = top_down_frames(np.cos(yaw)[:, None] * e1 + np.sin(yaw)[:, None] * e2, u)
            t[k] = p[rng.integers(0, len(p), size=n)]
    R = perturb_rotations(R, np.deg2rad(noise_deg), rng)
    reason = None
    if fallback:
        reason = f"no antipodal pair in crop(s) {fallback}: seeded with random top-down grasps there"
    return Seeds(R, t, w, counts, reason)


#: Seed samplers a planner can be asked for; the first is the default.
SAMPLERS = ("image_antipodal", "normal_pairs")


def draw_seeds(sampler: str, *, crop_points: np.ndarray, centers: np.ndarray, scene=None, crop_radius: float = 0.1,
               instances: np.ndarray | None = None, n: int = 256, up=(0.0, 0.0, 1.0), noise_deg: float = 15.0,
               rng: np.random.Generator, clearance: float = 0.005) -> Seeds:
    """``n`` seeds per crop from ``sampler``: ``image_antipodal`` (``planners.image_seeds``, on the
    observed scene; without one, on the crops' own points) or ``normal_pairs`` (3-D normal pairs
    on the crop points, :func:`sample_seeds`)."""
    if sampler == "normal_pairs":
        return sample_seeds(crop_points, n=n, up=up, noise_deg=noise_deg, rng=rng)
    if sampler != "image_antipodal":
        raise ValueError(f"sampler: expected one of {list(SAMPLERS)}, got {sampler!r}")
    from planners.image_seeds import sample_image_seeds
    from planners.scene import observe_scene

    if scene is None:
        scene = observe_scene(np.concatenate(list(crop_points)), up=up, fit_plane=False, lowest_point_fallback=False)
    return sample_image_seeds(scene, centers, crop_radius=crop_radius, instances=instances, n=n, noise_deg=noise_deg,
                              rng=rng, clearance=clearance)
