"""Depth image <-> world points: the one pinhole convention shared by the simulator and the service.

OpenCV's: intrinsics ``K`` (3x3, pixels), camera frame x right, y down, z forward (the optical
axis), ``T_world_camera`` (4x4) maps camera -> world. Pixel (u, v) = (column, row) of a depth
image back-projects through image coordinates (u, v) -- not (u + 0.5, v + 0.5) -- so a principal
point at the image centre of a W x H image is ((W - 1) / 2, (H - 1) / 2) in this convention.
Depth is the z coordinate in the camera frame (what RGB-D drivers report), not the ray length.

numpy only: the service imports this module for depth-frame input and must never import ``sim``.
Bad arguments raise ``ValueError`` naming the argument.
"""
from __future__ import annotations

import numpy as np

__all__ = ["check_intrinsics", "check_camera_pose", "valid_depth", "backproject", "project", "in_box", "check_box"]


def check_intrinsics(K, name: str = "K") -> np.ndarray:
    """(3, 3) float64 pinhole matrix with positive focal lengths and last row (0, 0, 1)."""
    a = np.asarray(K, dtype=np.float64)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite 3x3 intrinsics matrix, got shape {a.shape}")
    if not (a[0, 0] > 0 and a[1, 1] > 0) or a[1, 0] != 0 or not np.array_equal(a[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"{name}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {a.tolist()}")
    return a


def check_camera_pose(T, name: str = "T_world_camera") -> np.ndarray:
    """(4, 4) float64 rigid transform: a rotation (orthonormal, det +1 within 1e-4) and last row (0, 0, 0, 1)."""
    a = np.asarray(T, dtype=np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite 4x4 homogeneous matrix, got shape {a.shape}")
    R = a[:3, :3]
    # 1e-4: poses arrive as float32 on the wire and from calibration files with a few digits.
    if not np.array_equal(a[3], [0.0, 0.0, 0.0, 1.0]) or np.abs(R.T @ R - np.eye(3)).max() > 1e-4 \
            or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: expected a rigid transform (rotation + translation, last row 0 0 0 1)")
    return a


def _check_depth(depth, name: str = "depth") -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2 or min(d.shape) < 1 or not np.issubdtype(d.dtype, np.floating):
        raise ValueError(f"{name}: expected an H x W float array of metres, got dtype {d.dtype} shape {d.shape}")
    return d


def valid_depth(depth, max_range: float | None = None) -> np.ndarray:
    """(H, W) bool: a finite depth > 0 (0 and NaN are how drivers report "no return") and, when
    ``max_range`` is given, not beyond it."""
    d = _check_depth(depth)
    if max_range is not None and not (np.isfinite(max_range) and max_range > 0):
        raise ValueError(f"max_range: expected metres > 0 or None, got {max_range!r}")
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0)
        if max_range is not None:
            ok &= d <= max_range
    return ok


def backproject(depth, K, T_world_camera, max_range: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth image -> world points.

    depth (H, W) metres along the optical axis; K (3, 3); T_world_camera (4, 4) camera -> world.
    Returns (points (N, 3) float64 world frame, valid (H, W) bool): one point per valid pixel
    (:func:`valid_depth`), in row-major pixel order (``np.nonzero(valid)``).
    """
    d = _check_depth(depth)
    Kc = check_intrinsics(K)
    T = check_camera_pose(T_world_camera)
    valid = valid_depth(d, max_range)
    v, u = np.nonzero(valid)
    z = d[v, u].astype(np.float64)
    fx, s, cx, fy, cy = Kc[0, 0], Kc[0, 1], Kc[0, 2], Kc[1, 1], Kc[1, 2]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    pts_cam = np.stack([x * z, y * z, z], axis=1)
    return pts_cam @ T[:3, :3].T + T[:3, 3], valid


def project(points, K, T_world_camera) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> (pixel coordinates (N, 2) float64 as (u, v), depth z (N,) in the
    camera frame). Points behind the camera (z <= 0) get NaN coordinates."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {p.shape}")
    Kc = check_intrinsics(K)
    T = check_camera_pose(T_world_camera)
    R, t = T[:3, :3], T[:3, 3]
    pc = (p - t) @ R  # R^T (p - t), row-wise
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.where(z[:, None] > 0, pc[:, :2] / z[:, None], np.nan)
    u = Kc[0, 0] * xy[:, 0] + Kc[0, 1] * xy[:, 1] + Kc[0, 2]
    v = Kc[1, 1] * xy[:, 1] + Kc[1, 2]
    return np.stack([u, v], axis=1), z


def check_box(box, name: str = "workspace") -> np.ndarray:
    """(6,) float64 ``(x_lo, y_lo, z_lo, x_hi, y_hi, z_hi)`` with lo < hi on every axis."""
    a = np.asarray(box, dtype=np.float64)
    if a.shape != (6,) or not np.all(np.isfinite(a)) or not np.all(a[:3] < a[3:]):
        raise ValueError(f"{name}: expected 6 finite numbers (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi) with lo < hi, "
                         f"got {np.asarray(box).tolist()}")
    return a


def in_box(points, box) -> np.ndarray:
    """(N,) bool: points (N, 3) inside the closed axis-aligned box ``(x_lo, y_lo, z_lo, x_hi, y_hi, z_hi)``."""
    b = check_box(box)
    p = np.asarray(points)
    return np.all((p >= b[:3]) & (p <= b[3:]), axis=1)
