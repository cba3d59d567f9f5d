"""Depth frame -> world-frame cloud + labels: the step before crop finding when a cell sends what
its camera gives (``depth``, ``intrinsics``, ``camera_pose``, optional ``mask``, ``workspace``).

The pinhole maths is ``planners.camera.backproject`` (the one convention, CONVENTIONS.md: OpenCV
optical frame, pixel (u, v) at image coordinates (u, v)); this module adds what a request needs
around it: uint16 depth in sensor units, segmentation masks (0 = background) as the service's
labels (-1 = background), the workspace clip, and errors that name the request field. numpy only.
The result is exactly the cloud the simulator stores for the same frame (``sim.world.Camera``
back-projects with the same function, clips in float64, then rounds to float32), so a depth frame
and its cloud give the same crops and scores.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planners.camera import backproject, check_box, check_camera_pose, check_intrinsics, in_box

__all__ = ["DepthCloud", "frame_to_cloud"]

#: A driver frame is at most a few megapixels; the body limit bounds it anyway, this catches a
#: (1, 10^7) "image" whose shape makes no sense before any maths runs.
MAX_SIDE = 8192


@dataclass(frozen=True)
class DepthCloud:
    points: np.ndarray  # (N, 3) float32 world frame, row-major pixel order
    labels: np.ndarray | None  # (N,) int64 instance ids (-1 background) when a mask was sent
    pixels: int  # H * W
    valid_pixels: int  # depth > 0, finite, within max_range
    in_workspace: int  # of those, inside the workspace box (= N)

    def summary(self) -> dict[str, int | str]:
        return {"source": "depth", "pixels": self.pixels, "valid_pixels": self.valid_pixels,
                "points": int(len(self.points))}


def _depth_metres(depth: np.ndarray, depth_scale: float | None) -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2 or min(d.shape) < 1 or max(d.shape) > MAX_SIDE:
        raise ValueError(f"depth: expected an H x W image (1..{MAX_SIDE} px a side), got shape {d.shape}")
    if d.dtype.kind in "iu":
        if depth_scale is None:
            raise ValueError("depth_scale: required with integer depth (metres per unit, e.g. 0.001 for millimetres)")
        if d.size and d.min() < 0:
            raise ValueError("depth: integer depth must be >= 0 (0 = no return)")
        return d.astype(np.float64) * depth_scale
    if d.dtype.kind != "f":
        raise ValueError(f"depth: expected numbers, got dtype {d.dtype}")
    # float depth is metres unless a scale says otherwise; kept in its own dtype so that a float32
    # frame back-projects bit for bit like the simulator's
    return d if depth_scale is None else d.astype(np.float64) * depth_scale


def _check_intrinsics(K) -> np.ndarray:
    a = np.asarray(K, dtype=np.float64)
    if a.shape == (3, 3) and np.all(np.isfinite(a)):
        det = float(np.linalg.det(a))
        if not abs(det) > 1e-12:
            raise ValueError(f"intrinsics: K is not invertible (det = {det:g}); expected "
                             f"[[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 pixels")
    return check_intrinsics(a, "intrinsics")


def _mask_labels(mask, shape: tuple[int, int]) -> np.ndarray:
    m = np.asarray(mask)
    if m.shape != shape:
        raise ValueError(f"mask: shape {tuple(m.shape)} differs from depth's {shape} (one id per pixel)")
    if m.dtype.kind == "f":
        if not np.all(np.isfinite(m)) or np.any(m != np.round(m)):
            raise ValueError("mask: expected integer instance ids per pixel")
    elif m.dtype.kind not in "iub":
        raise ValueError(f"mask: expected integer instance ids per pixel, got dtype {m.dtype}")
    m = m.astype(np.int64)
    # segmentation masks mark background with 0 (some drivers with -1); the service's background is -1
    return np.where(m > 0, m, -1)


def frame_to_cloud(depth, intrinsics, camera_pose, *, mask=None, depth_scale: float | None = None,
                   workspace=None, max_range: float | None = None) -> DepthCloud:
    """Back-project every valid pixel (finite depth > 0, not beyond ``max_range`` metres) to the world
    frame, keep those inside ``workspace`` ``(x_lo, y_lo, z_lo, x_hi, y_hi, z_hi)``, and carry the
    mask's id of each as its label. ValueError naming the field when the frame is unusable."""
    d = _depth_metres(depth, depth_scale)
    K = _check_intrinsics(intrinsics)
    T = check_camera_pose(camera_pose, "camera_pose")
    labels_img = None if mask is None else _mask_labels(mask, d.shape)
    box = None if workspace is None else check_box(workspace, "workspace")
    if max_range is not None and not (np.isfinite(max_range) and max_range > 0):
        raise ValueError(f"max_range: expected metres > 0, got {max_range!r}")
    pts, valid = backproject(d, K, T, max_range=max_range)
    n_valid = len(pts)
    if n_valid == 0:
        why = "0, NaN, inf" + (f" or beyond max_range {max_range:g} m" if max_range is not None else "")
        raise ValueError(f"depth: no valid pixel in the {d.shape[1]}x{d.shape[0]} frame (all {why})")
    v, u = np.nonzero(valid)
    if box is not None:
        keep = in_box(pts, box)
        if not keep.any():
            raise ValueError(f"workspace: none of the {n_valid} valid pixels back-projects inside the box "
                             f"{box.tolist()} (check camera_pose: T_world_camera, camera -> world)")
        pts, v, u = pts[keep], v[keep], u[keep]
    labels = None if labels_img is None else labels_img[v, u]
    return DepthCloud(points=pts.astype(np.float32), labels=labels, pixels=int(d.size), valid_pixels=n_valid,
                      in_workspace=int(len(pts)))
