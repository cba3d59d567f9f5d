"""What the planner knows of the observed scene besides the encoded crops: a voxel-downsampled
copy of the uploaded cloud (with its instance labels) and the support plane.

The encoded crops are resampled to the network's point count and cover only r_c around each
centre; admissibility (a hand free of observed points, above the table) and the single-view seed
sampler need the whole observation. One :class:`ObservedScene` per session; its ``nbytes`` counts
against the session budget like the crops do.

Support plane ``(n, d)``: ``n . p = d`` on the surface, unit ``n`` pointing into the free half-space
(``planners.crops.fit_table_plane``'s convention). Sources, first that applies:
``given`` (the client's ``plane``), ``fitted`` (RANSAC on the cloud: the table is in the cloud),
``lowest_point`` (no table in the cloud: the plane perpendicular to ``up`` through the lowest
observed point, i.e. the objects stand on something), or ``none`` when the caller turns the
fallback off.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from model.pose import as_points

__all__ = ["ObservedScene", "observe_scene", "check_plane", "voxel_downsample", "SCENE_VOXEL", "COARSE_VOXEL"]

#: m. 3 mm keeps every pixel of a 320x240 camera at 1 m (3.5 mm apart) and bounds a 640x480 frame
#: to what the free-space test can afford; the hand's boxes are 10+ mm thick, so no point slips
#: through.
SCENE_VOXEL = 0.003
#: m. The hand-collision test's cloud: every hand box is at least 21 mm thick, so an observed
#: surface crossing one shows there at 6 mm as well, with a quarter of the points to transform.
COARSE_VOXEL = 0.006
#: A fitted plane is a support only when at most this share of the points lies more than
#: BELOW_TOL (m) beneath it (sensor noise and the table's own edge).
MAX_BELOW_FRAC = 0.05
BELOW_TOL = 0.01


@dataclass
class ObservedScene:
    """points (N, 3) float32 world frame, voxel-downsampled; labels (N,) int32 instance ids (-1:
    background or unlabelled); plane (4,) float64 ``[nx, ny, nz, d]`` or None; plane_source
    ``given | fitted | lowest_point | none``; up (3,) unit; voxel (m); n_input: points uploaded."""

    points: np.ndarray
    labels: np.ndarray
    plane: np.ndarray | None
    plane_source: str
    up: np.ndarray
    voxel: float
    n_input: int
    timings: dict[str, float] = field(default_factory=dict)
    _clouds: dict = field(default_factory=dict, repr=False, compare=False)

    def cloud(self, min_height: float | None = None, coarse: bool = False):
        """(points (P, 3) float32, labels (P,), cKDTree) of the scene points higher than
        ``min_height`` above the plane (None: all), at the scene's voxel or at ``COARSE_VOXEL``.
        Kept until :meth:`release` (the planners ask on every CEM round and release when the
        plan is done, so that what a session holds between requests is what ``nbytes`` counts)."""
        key = (min_height, coarse)
        if key not in self._clouds:
            from scipy.spatial import cKDTree

            p, lab = self.points, self.labels
            if min_height is not None and self.plane is not None:
                m = self.height(p) > min_height
                p, lab = p[m], lab[m]
            if coarse:
                p, lab = voxel_downsample(p.astype(np.float64), lab, max(COARSE_VOXEL, self.voxel))
            p = np.ascontiguousarray(p, dtype=np.float32)
            self._clouds[key] = (p, lab, cKDTree(p) if len(p) else None)
        return self._clouds[key]

    def release(self) -> None:
        """Drop the clouds and KD-trees :meth:`cloud` built (a few ms to rebuild)."""
        self._clouds = {}

    @property
    def has_labels(self) -> bool:
        return bool(np.any(self.labels >= 0))

    @property
    def nbytes(self) -> int:
        return int(self.points.nbytes + self.labels.nbytes + 4 * 8 + 3 * 8)

    def height(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (m) of points (..., 3) above the plane; along ``up`` from the origin
        when there is no plane."""
        if self.plane is None:
            return p @ self.up
        return p @ self.plane[:3] - self.plane[3]

    def to_dict(self) -> dict:
        return {"points": self.points, "labels": self.labels,
                "plane": None if self.plane is None else [float(v) for v in self.plane],
                "plane_source": self.plane_source, "up": [float(v) for v in self.up], "voxel": self.voxel,
                "n_input": self.n_input}


def check_plane(plane, name: str = "plane") -> np.ndarray:
    """``[nx, ny, nz, d]`` -> float64 (4,) with unit n (d rescaled with it); ValueError naming ``name``."""
    a = np.asarray(plane, dtype=np.float64)
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected 4 finite numbers [nx, ny, nz, d], got {np.asarray(plane).tolist()}")
    n = float(np.linalg.norm(a[:3]))
    if n < 1e-6:
        raise ValueError(f"{name}: the normal (first three numbers) must be non-zero")
    return a / n


def voxel_downsample(points: np.ndarray, labels: np.ndarray | None, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel: the first input point that falls in it (a real observation,
    with its own label, rather than a centroid that can land between two touching objects)."""
    lab = np.full(len(points), -1, np.int32) if labels is None else np.asarray(labels).astype(np.int32)
    if voxel <= 0 or len(points) == 0:
        return points.astype(np.float32), lab
    key = np.floor(points / voxel).astype(np.int64)
    key -= key.min(0)
    dims = key.max(0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    _, first = np.unique(flat, return_index=True)
    first.sort()
    return points[first].astype(np.float32), lab[first]


def observe_scene(points, labels=None, *, up=(0.0, 0.0, 1.0), plane=None, voxel: float = SCENE_VOXEL,
                  fit_plane: bool = True, lowest_point_fallback: bool = True, seed: int | None = 0) -> ObservedScene:
    """The planner's copy of one observation.

    points (N, 3) world frame; labels (N,) optional instance ids (< 0 background); up: world up;
    plane: optional client plane ``[nx, ny, nz, d]`` (wins over fitting); voxel: downsampling (m).
    """
    t0 = time.perf_counter()
    pts = as_points(points, "points", min_count=0).astype(np.float64)
    u = np.asarray(up, dtype=np.float64)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
        raise ValueError(f"up: expected a finite non-zero 3-vector, got {np.asarray(up).tolist()}")
    u = u / np.linalg.norm(u)
    if not (isinstance(voxel, (int, float, np.floating)) and np.isfinite(voxel) and 0 <= voxel <= 0.05):
        raise ValueError(f"voxel: expected metres in [0, 0.05], got {voxel!r}")
    if labels is not None:
        lab = np.asarray(labels)
        if lab.shape != (len(pts),):
            raise ValueError(f"labels: expected shape ({len(pts)},), got {lab.shape}")
    vp, vl = voxel_downsample(pts, labels, float(voxel))
    timings = {"voxel": time.perf_counter() - t0}
    t1 = time.perf_counter()
    source, pl = "none", None
    if plane is not None:
        pl, source = check_plane(plane), "given"
    elif len(vp):
        if fit_plane:
            from planners.crops import fit_table_plane

            fit = fit_table_plane(vp.astype(np.float64), u, np.random.default_rng(seed))
            # A support has (almost) nothing beneath it: a horizontal slab through the middle of
            # a lump of points can hold enough inliers, a table cannot have half the scene below it.
            if fit is not None and np.mean(vp @ fit[0] - fit[1] < -BELOW_TOL) <= MAX_BELOW_FRAC:
                pl, source = np.array([*fit[0], fit[1]]), "fitted"
        if pl is None and lowest_point_fallback:
            pl, source = np.array([*u, float((vp @ u).min())]), "lowest_point"
    timings["plane"] = time.perf_counter() - t1
    return ObservedScene(vp, vl, pl, source, u, float(voxel), len(pts), timings)
