"""Which poses a robot can execute in the observed scene, before any network is asked.

The paper's planners only limit the approach angle and keep the TCP inside the crop. A cell also
needs the hand to stay above the table and out of what the camera sees (issue 11):

* **table**: every corner of the fingers and palm, at the grasp and along the straight pre-grasp
  approach (``planners.hand``), lies at least ``clearance`` above the support plane;
* **collision_points**: at most ``max_hand_points`` observed points inside the finger or palm
  volume swept by that approach (a small count tolerates sensor speckle), the fingers grown by
  ``finger_margin`` on every side but the back: a finger that only grazes an observed surface
  (a can's rim, a box's edge) stops the cell's approach as surely as one inside it, and the
  depth camera places a surface a few mm off;
* **empty**: at least ``min_closing_points`` observed points between the open fingers and at
  least ``min_depth`` behind the fingertips, i.e. there is something to close on, deep enough
  in the pads to hold (the dataset's grasps hold their contacts 5-40 mm deep, data/README.md);
* **unseen** (the session knows the camera's ``viewpoint``): at most ``max_unseen_fraction`` of
  either finger's volume at the grasp lies behind an observed surface as the camera saw it. A
  single view hides every object's back; the fingers' test above only sees the points the
  camera saw, and a finger closing on the far side of a can or jar lands in the part the camera
  could not see (most household collisions of the cell: clients/replay/RESULTS.md J);
* **two_objects** (labelled clouds): the points between the fingers belong to one instance (a
  second one holds at most ``max_hand_points``): a grasp that spans two objects is not a pick,
  and in clutter it is where the unseen side of a neighbour gets hit.

The observed points are the session's voxel-downsampled scene (``planners.scene``), not the
crop: a finger can hit a neighbour that lies outside r_c. Points within ``clearance`` of the
plane belong to the table test, so a table seen by the camera does not count twice.
The test transforms the points near each pose (a KD-tree query per hand box) into its grasp frame;
the hand boxes (>= 21 mm thick) are tested against the scene at ``COARSE_VOXEL``, the closing
region against the full 3 mm cloud, whose point count its threshold refers to (cost:
bench/RESULTS.md).
"""
from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

from planners import hand
from planners.scene import SCENE_VOXEL

__all__ = ["AdmissibilityParams", "Admissibility", "check_admissibility", "table_mask", "pose_masks", "REASONS", "count_reasons",
           "unseen_fraction", "finger_samples"]

#: Why a candidate is dropped, in the order they are tested (a pose counts under its first).
REASONS = ("tilt", "outside_crop", "table", "collision_points", "unseen", "empty", "two_objects")
#: The ones this module's scene tests decide (the first two are the paper's pose limits).
SCENE_REASONS = REASONS[2:]


@dataclass(frozen=True)
class AdmissibilityParams:
    """On by default; ``table=False, free_space=False`` is the paper's unconstrained planner."""

    table: bool = True  # hand above the support plane
    free_space: bool = True  # no observed point in the hand; something between the fingers
    clearance: float = 0.005  # m between the hand and the plane
    max_hand_points: int = 2  # observed points tolerated inside the swept finger/palm volume
    min_closing_points: int = 5  # observed points needed between the open fingers ...
    min_depth: float = 0.01  # m ... at least this far inside the pads (behind the fingertips)
    pre_grasp: float = hand.PRE_GRASP_DISTANCE  # m of straight approach swept behind the grasp
    finger_margin: float = 0.004  # m the fingers are grown by for the collision_points test
    unseen: bool = True  # fingers in space the camera saw (needs the session's viewpoint)
    max_unseen_fraction: float = 0.0  # share of a finger's volume tolerated behind observed surfaces
    #: ``unseen`` on the fingers swept along the straight approach, not at the grasp only. Off: on val
    #: it removed no collision and cost clutter successes (clients/replay/RESULTS.md P)
    unseen_approach: bool = False
    #: range-image pixels (about one voxel each) every observed surface is grown sideways by for
    #: ``unseen``: the fingers keep off silhouettes the camera sampled edge-on (RESULTS.md Q)
    unseen_dilation_px: int = 0

    def __post_init__(self) -> None:
        for name in ("table", "free_space", "unseen"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        for name, lo, hi in (("clearance", 0.0, 0.1), ("pre_grasp", 0.0, 0.5), ("min_depth", 0.0, hand.FINGER_DEPTH),
                             ("finger_margin", 0.0, 0.01)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not (np.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name}: expected metres in [{lo}, {hi}], got {v!r}")
        for name in ("max_hand_points", "min_closing_points", "unseen_dilation_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name}: expected an integer >= 0, got {v!r}")
        v = self.max_unseen_fraction
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not (np.isfinite(v) and 0 <= v <= 1):
            raise ValueError(f"max_unseen_fraction: expected a share in [0, 1], got {v!r}")

    def applies(self, scene) -> bool:
        """Whether any test can run against ``scene``: ``unseen`` needs the scene's viewpoint, so
        ``table=False, free_space=False`` on a scene without one is the paper's planner exactly."""
        return scene is not None and bool(self.table or self.free_space
                                          or (self.unseen and getattr(scene, "viewpoint", None) is not None))

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Admissibility:
    """Per-pose masks (M,) bool, True = the pose fails that test; ``ok`` = fails none. Tests run
    in the order table, collision_points, unseen, empty / two_objects, each only on the poses that
    passed the ones before (a pose counts under its first failing test), so a later mask is False
    where an earlier one is True. hand_points / closing_points: (M,) counts (-1 where not run);
    unseen_fraction: (M,) the larger finger's share behind observed surfaces (-1 where not run)."""

    table: np.ndarray
    collision_points: np.ndarray
    unseen: np.ndarray
    empty: np.ndarray
    two_objects: np.ndarray
    hand_points: np.ndarray
    closing_points: np.ndarray
    unseen_fraction: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        return ~(self.table | self.collision_points | self.unseen | self.empty | self.two_objects)

    def first_failure(self) -> list[str | None]:
        """Per pose, the first test it fails (``REASONS`` order), or None."""
        masks = [(r, getattr(self, r)) for r in SCENE_REASONS]
        return [next((r for r, m in masks if m[i]), None) for i in range(len(self.table))]


def _box_arrays(boxes) -> tuple[np.ndarray, np.ndarray]:
    return np.stack([b[0] for b in boxes]).astype(np.float32), np.stack([b[1] for b in boxes]).astype(np.float32)


_SWEPT_CACHE: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _swept(pre_grasp: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B, 3) lo, (B, 3) hi of the swept hand boxes and their (B * 8, 3) corners."""
    if pre_grasp not in _SWEPT_CACHE:
        boxes = hand.swept_boxes(hand.MAX_OPENING, pre_grasp)
        lo, hi = _box_arrays(boxes)
        corners = np.concatenate([hand.box_corners(a, b) for a, b in boxes])
        _SWEPT_CACHE[pre_grasp] = (lo, hi, corners)
    return _SWEPT_CACHE[pre_grasp]


def grown_fingers(lo: np.ndarray, hi: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The swept boxes with the fingers (all but the last, the palm) grown by ``margin`` along x,
    y and ahead of the fingertips (+z); behind them they run into the palm, which stays as it is."""
    lo, hi = lo.copy(), hi.copy()
    lo[:-1, :2] -= margin
    hi[:-1] += margin
    return lo, hi


def table_mask(R: np.ndarray, t: np.ndarray, plane, params: AdmissibilityParams = AdmissibilityParams()) -> np.ndarray:
    """(M,) bool, True = a corner of the swept hand comes closer than ``params.clearance`` to the
    plane ``[nx, ny, nz, d]`` (the **table** test). R (M, 3, 3), t (M, 3) ``T_world_grasp``."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    _, _, corners = _swept(float(params.pre_grasp))
    n, d = np.asarray(plane[:3], np.float64), float(plane[3])
    # corner heights: n . (t + R c) - d, for every corner c of every swept box
    h = (t @ n - d)[:, None] + np.einsum("mij,cj,i->mc", R, corners, n)
    return h.min(1) < params.clearance


def check_admissibility(R: np.ndarray, t: np.ndarray, scene, params: AdmissibilityParams = AdmissibilityParams()
                        ) -> Admissibility:
    """R (M, 3, 3), t (M, 3) ``T_world_grasp``; scene: ``planners.scene.ObservedScene`` (or None:
    every test passes). A test whose input is missing passes: no plane -> no table test."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    M = len(R)
    false = np.zeros(M, dtype=bool)
    out = Admissibility(false.copy(), false.copy(), false.copy(), false.copy(), false.copy(), np.full(M, -1),
                        np.full(M, -1), np.full(M, -1.0))
    if scene is None or M == 0:
        return out
    lo, hi, _ = _swept(float(params.pre_grasp))
    keep = None
    if params.table and scene.plane is not None:
        out.table = table_mask(R, t, scene.plane, params)
        keep = float(params.clearance)
    live = np.flatnonzero(~out.table)
    if params.free_space and live.size:
        # cheapest first, and each test only on the poses that passed the ones before (a pose is
        # counted under its first failing test, so the later ones need not run for it)
        g_lo, g_hi = grown_fingers(lo, hi, float(params.finger_margin))
        hand_n = _hand_counts(scene, keep, R[live], t[live], list(zip(g_lo, g_hi)))
        out.hand_points[live] = hand_n
        out.collision_points[live] = hand_n > params.max_hand_points
        live = live[hand_n <= params.max_hand_points]
    if params.unseen and live.size and scene.viewpoint is not None:
        frac = unseen_fraction(R[live], t[live], scene, keep,
                               pre_grasp=float(params.pre_grasp) if params.unseen_approach else 0.0,
                               dilation=int(params.unseen_dilation_px))
        out.unseen_fraction[live] = frac
        out.unseen[live] = frac > params.max_unseen_fraction
        live = live[frac <= params.max_unseen_fraction]
    if params.free_space and live.size:
        c_lo, c_hi = hand.closing_region()
        c_hi = c_hi.copy()
        c_hi[2] = -params.min_depth  # a surface only touched by the fingertips is no grasp
        close_n, second = _closing_counts(scene, keep, R[live], t[live], (c_lo, c_hi))
        out.closing_points[live] = close_n
        out.empty[live] = close_n < params.min_closing_points
        out.two_objects[live] = (close_n >= params.min_closing_points) & (second > params.max_hand_points)
    return out


#: Sample points per finger box (x: behind the pad, y: across it, z: along the approach), at the
#: centres of a regular grid: 6.6 x 5.3 x 6.7 mm cells, finer than the 3 mm voxels' image is not.
FINGER_SAMPLES = (4, 4, 8)
#: m a sample must lie behind the observed surface to count as unseen: one voxel, the range
#: image's own quantisation.
UNSEEN_TOL = SCENE_VOXEL


def finger_samples(pre_grasp: float = 0.0) -> list[np.ndarray]:
    """Per finger box (``hand.finger_boxes`` at the full opening), (S, 3) points filling it; with
    ``pre_grasp`` > 0 the box the finger sweeps on its straight approach from that far back, at the
    same sample spacing along z."""
    n = np.asarray(FINGER_SAMPLES)
    n[2] = int(np.ceil(n[2] * (hand.FINGER_LENGTH + pre_grasp) / hand.FINGER_LENGTH - 1e-9))
    grid = np.stack(np.meshgrid(*[(np.arange(k) + 0.5) / k for k in n], indexing="ij"), -1).reshape(-1, 3)
    out = []
    for lo, hi in hand.finger_boxes(hand.MAX_OPENING):
        lo = lo - np.array([0.0, 0.0, pre_grasp])
        out.append(lo + grid * (hi - lo))
    return out


@functools.lru_cache(maxsize=8)
def _finger_samples_t(pre_grasp: float) -> tuple[np.ndarray, ...]:
    """(3, S) float32 per finger: what ``unseen_fraction`` multiplies on every CEM round."""
    return tuple(np.ascontiguousarray(s.T, dtype=np.float32) for s in finger_samples(pre_grasp))


def unseen_fraction(R: np.ndarray, t: np.ndarray, scene, keep: float | None = None, pre_grasp: float = 0.0,
                    dilation: int = 0) -> np.ndarray:
    """(M,) per pose, the larger of the two fingers' shares of sample points (``finger_samples``;
    swept back ``pre_grasp`` m along the approach when > 0) that lie more than ``UNSEEN_TOL`` behind
    the surface the camera at ``scene.viewpoint`` saw (``ObservedScene.range_image``). Samples within
    ``keep`` m of the support plane are left to the table test (the table hides what is under it).
    ``dilation``: the observed surfaces grown sideways by that many pixels first
    (``planners.scene.dilate_occluders``)."""
    img = scene.range_image(dilation)
    M = len(R)
    if img is None or M == 0:
        return np.zeros(M)
    # straight into the virtual camera's frame: cam = Rv^T (t - o) + (Rv^T R) s, one batched GEMM
    B = np.matmul(img.R.T[None], R).astype(np.float32)  # (M, 3, 3)
    c0 = ((t - img.origin) @ img.R).astype(np.float32)  # (M, 3)
    by_table = keep is not None and scene.plane is not None
    if by_table:  # sample heights n . (t + R s) - d = (n . t - d) + (R^T n) . s, without world points
        n = np.asarray(scene.plane[:3], np.float64)
        h0 = (t @ n - float(scene.plane[3])).astype(np.float32)  # (M,) TCP height
        Rn = np.einsum("mij,i->mj", R, n).astype(np.float32)  # (M, 3) R^T n
    worst = np.zeros(M)
    for S in _finger_samples_t(float(pre_grasp)):
        cam = np.matmul(B, S).transpose(0, 2, 1) + c0[:, None, :]  # (M, S, 3)
        occ = img.occluded_cam(cam, UNSEEN_TOL)
        if by_table:
            valid = (h0[:, None] + Rn @ S) > keep
            frac = (occ & valid).sum(1) / np.maximum(valid.sum(1), 1)
        else:
            frac = occ.mean(1)
        worst = np.maximum(worst, frac)
    return worst


def _in_box(pts: np.ndarray, R: np.ndarray, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, tree,
            closed_hi=(True, True, True)) -> tuple[np.ndarray, np.ndarray]:
    """(pose, point) index pairs with the point inside box [lo, hi] of the pose's grasp frame
    (half-open at ``hi`` along the axes where ``closed_hi`` is False, so that the pieces of one
    box count a point on their shared face once).

    One KD-tree join of the poses' box centres with the points (the box's bounding sphere) keeps
    the exact test to the points near each pose: the whole scene per pose costs seconds per
    thousand poses once the table is in view."""
    from scipy.spatial import cKDTree

    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo) / 2) + 1e-6
    sdm = cKDTree(t + R @ centre).sparse_distance_matrix(tree, radius, output_type="ndarray")
    pose, idx = sdm["i"].astype(np.int64), sdm["j"].astype(np.int64)
    if len(pose) == 0:
        return pose, idx
    Rp = R.astype(np.float32)[pose]
    d = pts[idx] - t.astype(np.float32)[pose]
    g = d[:, 0, None] * Rp[:, 0, :] + d[:, 1, None] * Rp[:, 1, :] + d[:, 2, None] * Rp[:, 2, :]  # R^T (p - t)
    hi32 = hi.astype(np.float32)
    upper = np.where(np.asarray(closed_hi), g <= hi32, g < hi32)
    inside = np.all((g >= lo.astype(np.float32)) & upper, axis=1)
    return pose[inside], idx[inside]


#: m. Boxes are cut into pieces about this long before the KD-tree join: a long box's bounding
#: sphere holds many times its volume, and every point in it is a pair to test.
PIECE = 0.06


def _pieces(lo: np.ndarray, hi: np.ndarray, piece: float = PIECE) -> list[tuple[np.ndarray, np.ndarray, tuple]]:
    """Split box [lo, hi] into a grid of sub-boxes at most about ``piece`` long per axis:
    (lo, hi, closed_hi) each, closed at ``hi`` only where the piece ends the box."""
    n = np.maximum(1, np.ceil((hi - lo) / piece - 1e-9).astype(int))
    edges = [np.linspace(lo[k], hi[k], n[k] + 1) for k in range(3)]
    return [(np.array([edges[0][i], edges[1][j], edges[2][k]]),
             np.array([edges[0][i + 1], edges[1][j + 1], edges[2][k + 1]]),
             (i == n[0] - 1, j == n[1] - 1, k == n[2] - 1))
            for i in range(n[0]) for j in range(n[1]) for k in range(n[2])]


def _disjoint_hand(boxes) -> list[tuple[np.ndarray, np.ndarray]]:
    """The swept fingers + palm as boxes that do not overlap: behind the palm's front face a
    finger lies inside the palm's box (its x, y range is within the palm's, and both are swept
    the same distance), so the fingers are kept only in front of it and each point counts once."""
    *fingers, (p_lo, p_hi) = [(np.asarray(a, np.float64), np.asarray(b, np.float64)) for a, b in boxes]
    out = []
    for f_lo, f_hi in fingers:
        assert np.all(f_lo[:2] >= p_lo[:2]) and np.all(f_hi[:2] <= p_hi[:2]) and f_lo[2] >= p_lo[2]
        f_lo = f_lo.copy()
        f_lo[2] = max(f_lo[2], np.nextafter(np.float32(p_hi[2]), np.float32(1.0)))
        out.append((f_lo, f_hi))
    return [*out, (p_lo, p_hi)]


def _hand_counts(scene, keep: float | None, R: np.ndarray, t: np.ndarray, boxes) -> np.ndarray:
    """Per pose: observed points (of the scene's coarse cloud) inside any hand box. keep: only
    points higher than this above the plane (None: all)."""
    M = len(R)
    coarse, _, tree = scene.cloud(keep, coarse=True)
    if len(coarse) == 0:
        return np.zeros(M, dtype=np.int64)
    n = np.zeros(M, dtype=np.int64)
    for lo, hi in _disjoint_hand(boxes):
        for plo, phi, closed in _pieces(lo, hi):
            pose, _ = _in_box(coarse, R, t, plo, phi, tree, closed)
            n += np.bincount(pose, minlength=M)
    return n


def _closing_counts(scene, keep: float | None, R: np.ndarray, t: np.ndarray, closing) -> tuple[np.ndarray, np.ndarray]:
    """Per pose: observed points (of the full voxel cloud) inside the closing region, and those of
    the second most represented instance among them."""
    M = len(R)
    close_n, second = np.zeros(M, dtype=np.int64), np.zeros(M, dtype=np.int64)
    fine, labels, tree = scene.cloud(keep)
    if len(fine) == 0:
        return close_n, second
    found = [_in_box(fine, R, t, plo, phi, tree, closed)
             for plo, phi, closed in _pieces(np.asarray(closing[0], np.float64), np.asarray(closing[1], np.float64))]
    pose = np.concatenate([p for p, _ in found])
    idx = np.concatenate([i for _, i in found])
    close_n = np.bincount(pose, minlength=M)
    ids = np.unique(labels[labels >= 0])
    if len(ids) > 1 and len(pose):
        per = np.zeros((M, len(ids) + 1), dtype=np.int64)  # last column: unlabelled points
        lab = labels[idx]
        col = np.where(lab >= 0, np.searchsorted(ids, lab), len(ids))
        np.add.at(per, (pose, col), 1)
        second = np.sort(per[:, :-1], axis=1)[:, -2]
    return close_n, second


def reason_text(reason: str, *, max_approach_deg: float, crop_radius: float,
                params: AdmissibilityParams = AdmissibilityParams()) -> str:
    """What a pose dropped for ``reason`` (a member of ``REASONS``) failed, for a plan's ``reason``
    string: "N of M candidate(s) <this> dropped"."""
    texts = {"tilt": f"over the {max_approach_deg:g} deg tilt limit",
             "outside_crop": f"farther than r_c={crop_radius:g} m from their crop centre",
             "table": f"closer than {params.clearance:g} m to the support plane",
             "collision_points": "with observed points inside the hand or its approach",
             "unseen": "with a finger where the camera could not see",
             "empty": "with nothing (deep enough) between the fingers",
             "two_objects": "closing on two objects at once"}
    if reason not in texts:
        raise ValueError(f"reason: expected one of {REASONS}, got {reason!r}")
    return texts[reason]


def count_reasons(masks: dict[str, np.ndarray]) -> dict[str, int]:
    """{reason: (M,) bool failing} -> {reason: poses whose FIRST failing test it is} (REASONS order)."""
    counts: dict[str, int] = {}
    taken = None
    for r in REASONS:
        m = masks.get(r)
        if m is None:
            continue
        m = np.asarray(m, dtype=bool)
        first = m if taken is None else (m & ~taken)
        counts[r] = int(first.sum())
        taken = m if taken is None else (taken | m)
    return counts


def pose_masks(R: np.ndarray, t: np.ndarray, crop: np.ndarray, centers: np.ndarray, *, up: np.ndarray,
               max_approach_deg: float, crop_radius: float, scene=None,
               params: AdmissibilityParams = AdmissibilityParams()) -> dict[str, np.ndarray]:
    """Every test the planners apply, as {reason: (M,) bool failing} plus "ok". The paper's two
    (approach within ``max_approach_deg`` of -up; TCP within r_c of its crop centre; a float32
    slack of 1e-6 keeps the boundary admissible) always run; the scene tests run, per
    ``params``, only on poses that pass those two, since nothing else will be scored."""
    from model.pose import approach_angle

    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    tilt = approach_angle(R, up) > np.deg2rad(max_approach_deg) + 1e-6
    far = np.linalg.norm(t - np.asarray(centers, np.float64)[crop], axis=1) > crop_radius + 1e-6
    masks = {"tilt": tilt, "outside_crop": far}
    live = np.flatnonzero(~(tilt | far))
    for r in SCENE_REASONS:
        masks[r] = np.zeros(len(R), dtype=bool)
    if params.applies(scene) and live.size:
        adm = check_admissibility(R[live], t[live], scene, params)
        for r in SCENE_REASONS:
            masks[r][live] = getattr(adm, r)
    masks["ok"] = ~np.any([masks[r] for r in REASONS], axis=0)
    return masks
