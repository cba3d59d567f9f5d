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

Viewpoint (optional): where the camera was, world frame. With it the scene knows which space the
camera saw as free (its rays crossed it before they hit a surface) and which it could not see
(behind a surface): :meth:`ObservedScene.range_image` re-projects the voxel copy onto a virtual
pinhole camera at the viewpoint, one pixel per voxel at the scene's median range, and the
admissibility test ``unseen`` keeps the fingers out of space the camera did not see.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from model.pose import as_points

__all__ = ["ObservedScene", "RangeImage", "observe_scene", "check_plane", "check_viewpoint", "voxel_downsample",
           "SCENE_VOXEL", "COARSE_VOXEL"]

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
#: Largest side (pixels) of the virtual range image; a coarser pixel beyond it.
MAX_IMAGE_SIDE = 2048


@dataclass
class RangeImage:
    """What a camera at ``origin`` saw: per pixel of a virtual pinhole camera (rotation ``R``:
    columns x, y, optical axis, world frame; focal ``f`` px; principal point ``c``) the range (m)
    to the nearest observed point, +inf where nothing was observed."""

    origin: np.ndarray
    R: np.ndarray
    f: float
    c: np.ndarray
    ranges: np.ndarray

    def occluded(self, points: np.ndarray, tol: float) -> np.ndarray:
        """(N,) bool: the point (world frame) lies more than ``tol`` m behind the observed surface
        along its ray from the origin (the camera could not see it). Points outside the image, or
        on a ray with no return, are not occluded: nothing says there is a surface in front of them."""
        return self.occluded_cam((np.asarray(points, np.float64) - self.origin) @ self.R, tol)

    def occluded_cam(self, cam: np.ndarray, tol: float) -> np.ndarray:
        """:meth:`occluded` for points already in the virtual camera's frame, (..., 3)."""
        x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        H, W = self.ranges.shape
        u = np.floor(self.f * x / zs + self.c[0])
        v = np.floor(self.f * y / zs + self.c[1])
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        flat = np.where(inside, v * W + u, 0).astype(np.int64)
        seen = self.ranges.ravel()[flat]
        return inside & (np.sqrt(x * x + y * y + z * z) > seen + tol)


def range_image(points: np.ndarray, origin: np.ndarray, voxel: float) -> RangeImage:
    """Z-buffer of ``points`` (N, 3) seen from ``origin``: the optical axis through their mean
    direction, one pixel per ``voxel`` at their median range, each point splatted on its pixel
    (nearest range wins) and one-pixel holes between voxels filled with their nearest neighbour's
    range (a voxel copy is not dense in the image everywhere; a surface must not look holed)."""
    from scipy.ndimage import minimum_filter

    o = np.asarray(origin, np.float64)
    d = np.asarray(points, np.float64) - o
    rng = np.linalg.norm(d, axis=1)
    ok = rng > 1e-6
    d, rng = d[ok], rng[ok]
    if len(d) == 0:
        return RangeImage(o, np.eye(3), 1.0, np.zeros(2), np.full((1, 1), np.inf, np.float32))
    z = (d / rng[:, None]).mean(0)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    cam = d @ R
    front = cam[:, 2] > 1e-6
    cam, rng = cam[front], rng[front]
    uv = cam[:, :2] / cam[:, 2:3]
    lo, hi = uv.min(0), uv.max(0)
    f = float(np.median(rng)) / max(float(voxel), 1e-4)
    f = min(f, (MAX_IMAGE_SIDE - 3) / max(float((hi - lo).max()), 1e-9))
    c = -lo * f + 1.0
    u = np.floor(uv[:, 0] * f + c[0]).astype(np.int64)
    v = np.floor(uv[:, 1] * f + c[1]).astype(np.int64)
    img = np.full((int(v.max()) + 2, int(u.max()) + 2), np.inf, np.float32)
    order = np.argsort(-rng)  # nearest written last: it wins
    img[v[order], u[order]] = rng[order]
    hole = ~np.isfinite(img)
    img[hole] = minimum_filter(img, size=3, mode="constant", cval=np.inf)[hole]
    return RangeImage(o, R, f, c, img)


def dilate_occluders(img: RangeImage, pixels: int) -> RangeImage:
    """``img`` with every surface grown sideways by ``pixels`` (a (2k+1)^2 minimum filter: each pixel
    takes the nearest range around it). A single view samples a surface it sees edge-on sparsely or
    not at all, so an object reaches a few mm past its observed silhouette; one pixel is about one
    voxel at the scene's median range."""
    from scipy.ndimage import minimum_filter

    if isinstance(pixels, bool) or not isinstance(pixels, (int, np.integer)) or pixels < 0:
        raise ValueError(f"pixels: expected an integer >= 0, got {pixels!r}")
    if pixels == 0:
        return img
    grown = minimum_filter(img.ranges, size=2 * int(pixels) + 1, mode="constant", cval=np.inf)
    return RangeImage(img.origin, img.R, img.f, img.c, grown)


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
    viewpoint: np.ndarray | None = None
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

    def range_image(self, dilation: int = 0) -> RangeImage | None:
        """The voxel copy as seen from ``viewpoint`` (None without one); cached like :meth:`cloud`.
        ``dilation`` > 0: every pixel takes the nearest range within that many pixels
        (:func:`dilate_occluders`)."""
        if self.viewpoint is None:
            return None
        if "range" not in self._clouds:
            self._clouds["range"] = range_image(self.points, self.viewpoint, self.voxel or SCENE_VOXEL)
        if not dilation:
            return self._clouds["range"]
        if ("range", dilation) not in self._clouds:
            self._clouds["range", dilation] = dilate_occluders(self._clouds["range"], dilation)
        return self._clouds["range", dilation]

    def release(self) -> None:
        """Drop the clouds and KD-trees :meth:`cloud` built (a few ms to rebuild)."""
        self._clouds = {}

    @property
    def has_labels(self) -> bool:
        return bool(np.any(self.labels >= 0))

    @property
    def nbytes(self) -> int:
        return int(self.points.nbytes + self.labels.nbytes + 4 * 8 + 3 * 8 + (0 if self.viewpoint is None else 3 * 8))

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
                "n_input": self.n_input, "viewpoint": None if self.viewpoint is None else [float(v) for v in self.viewpoint]}


def check_plane(plane, name: str = "plane") -> np.ndarray:
    """``[nx, ny, nz, d]`` -> float64 (4,) with unit n (d rescaled with it); ValueError naming ``name``."""
    a = np.asarray(plane, dtype=np.float64)
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected 4 finite numbers [nx, ny, nz, d], got {np.asarray(plane).tolist()}")
    n = float(np.linalg.norm(a[:3]))
    if n < 1e-6:
        raise ValueError(f"{name}: the normal (first three numbers) must be non-zero")
    return a / n


def check_viewpoint(viewpoint, name: str = "viewpoint") -> np.ndarray:
    """``[x, y, z]`` world frame -> float64 (3,); ValueError naming ``name``."""
    a = np.asarray(viewpoint, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected 3 finite numbers [x, y, z] (m, world frame), got {np.asarray(viewpoint).tolist()}")
    return a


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
                  fit_plane: bool = True, lowest_point_fallback: bool = True, seed: int | None = 0,
                  viewpoint=None) -> ObservedScene:
    """The planner's copy of one observation.

    points (N, 3) world frame; labels (N,) optional instance ids (< 0 background); up: world up;
    plane: optional client plane ``[nx, ny, nz, d]`` (wins over fitting); voxel: downsampling (m);
    viewpoint: optional camera position ``[x, y, z]`` (world frame), for the ``unseen`` test.
    """
    t0 = time.perf_counter()
    pts = as_points(points, "points", min_count=0).astype(np.float64)
    u = np.asarray(up, dtype=np.float64)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
        raise ValueError(f"up: expected a finite non-zero 3-vector, got {np.asarray(up).tolist()}")
    u = u / np.linalg.norm(u)
    vpt = None if viewpoint is None else check_viewpoint(viewpoint)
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
    return ObservedScene(vp, vl, pl, source, u, float(voxel), len(pts), vpt, timings)
