"""Single-view antipodal seeds in the spirit of Dex-Net 2.0's image sampler.

Dex-Net 2.0 (gqcnn ``AntipodalDepthImageGraspSampler``) finds top-down grasps on the depth image:
contacts on depth edges, pairs whose image-plane normals are antipodal within the friction cone,
within the gripper's width, then a grasp depth below the contacts. A camera 5-35 deg off vertical
rarely sees both sides of an object, so 3-D normal pairs starve (issue 11), while the object's
*outline seen along up* is always there. Per crop:

1. the scene points of the crop's object (its instance when labels exist), above the table;
2. rasterised into a top-view height image (``PIXEL`` cells in the plane perpendicular to up),
   gaps closed, holes filled; connected components separate objects that do not touch;
3. contacts = outline pixels, with outward 2-D normals from the gradient of the smoothed mask
   (the sign is known, unlike a single-view 3-D normal);
4. pairs within one component, opening <= ``max_width``, both normals inside the friction cone of
   the contact line, object material along the line between them;
5. TCP at the pair's midpoint, ``depth`` ~ U(5, 40) mm below the lower contact's top (the
   dataset's contact depths, data/README.md), never closer than ``clearance`` to the table;
   approach -up, closing axis along the pair; then the paper's 15 deg per-axis noise.

A crop without a pair still gets seeds: across the outline's principal (narrow) axis when it
fits the opening, else random top-down poses over its points; ``Seeds.reason`` says which.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from planners import hand
from planners.seeds import FRICTION_COEF, Seeds, _perp, perturb_rotations, top_down_frames

__all__ = ["sample_image_seeds", "top_view", "outline_pairs", "PIXEL", "DEPTH_RANGE"]

#: m per top-view pixel: at most the voxel spacing of a 640x480 frame at 1 m, and fine enough that
#: a 2 cm object spans 6 pixels.
PIXEL = 0.003
#: m below the contacts' top (data/README.md: contact depth inside the pads 5-40 mm).
DEPTH_RANGE = (0.005, 0.04)
#: Points this close to the plane are the table (or its noise), not the object's outline.
TABLE_BAND = 0.006
#: Opening left between the pads and the object on each side, as the data generator does.
WIDTH_MARGIN = 0.006
#: Most outline pixels paired per crop (O(P^2) pairs): a subsample keeps every part of the outline.
MAX_OUTLINE = 500


def top_view(ab: np.ndarray, h: np.ndarray, pixel: float = PIXEL):
    """Rasterise points (P, 2) in-plane coordinates with heights (P,) ->
    (mask (W, H) bool, height (W, H), origin (2,), component labels (W, H) int)."""
    origin = ab.min(0) - 3 * pixel
    ij = np.floor((ab - origin) / pixel).astype(np.int64)
    shape = tuple(ij.max(0) + 4)
    occ = np.zeros(shape, dtype=bool)
    occ[ij[:, 0], ij[:, 1]] = True
    hmap = np.full(shape, -np.inf)
    np.maximum.at(hmap, (ij[:, 0], ij[:, 1]), h)
    # Pixels are about as far apart as the camera's samples: closing fills the 1-pixel gaps
    # between neighbouring samples, filling makes a top face with a missed pixel solid.
    mask = ndimage.binary_fill_holes(ndimage.binary_closing(occ, structure=np.ones((3, 3)), iterations=1) | occ)
    filled = ndimage.maximum_filter(hmap, size=3)
    hmap = np.where(np.isfinite(hmap), hmap, filled)
    hmap = np.where(np.isfinite(hmap), hmap, np.nan)
    comp, _ = ndimage.label(mask, structure=np.ones((3, 3)))
    return mask, hmap, origin, comp


def outline_pairs(mask: np.ndarray, comp: np.ndarray, *, pixel: float = PIXEL, max_width: float,
                  friction_coef: float = FRICTION_COEF, rng: np.random.Generator):
    """Antipodal outline pixel pairs of a top-view mask.

    Returns (pix (E, 2, 2) pixel coordinates of the two contacts, widths (E,) m) in the mask's
    pixel frame; E may be 0.
    """
    edge = mask & ~ndimage.binary_erosion(mask, structure=np.ones((3, 3)))
    ii, jj = np.nonzero(edge)
    if len(ii) < 2:
        return np.zeros((0, 2, 2)), np.zeros(0)
    if len(ii) > MAX_OUTLINE:
        keep = np.sort(rng.choice(len(ii), MAX_OUTLINE, replace=False))
        ii, jj = ii[keep], jj[keep]
    sm = ndimage.gaussian_filter(mask.astype(np.float64), sigma=1.5)
    gi, gj = np.gradient(sm)
    nrm = -np.stack([gi[ii, jj], gj[ii, jj]], axis=1)  # outward: down the mask's slope
    ln = np.linalg.norm(nrm, axis=1)
    good = ln > 1e-6
    nrm[good] /= ln[good, None]
    p = np.stack([ii, jj], axis=1).astype(np.float64)
    a, b = np.triu_indices(len(p), k=1)
    a, b = a[good[a] & good[b]], b[good[a] & good[b]]
    a, b = a[comp[ii[a], jj[a]] == comp[ii[b], jj[b]]], b[comp[ii[a], jj[a]] == comp[ii[b], jj[b]]]
    d = p[b] - p[a]
    dist = np.linalg.norm(d, axis=1)
    # An outline pixel's centre sits half a pixel inside the surface on each side.
    width = (dist + 1.0) * pixel
    ok = (dist >= 2.0) & (width <= max_width)
    a, b, d, dist, width = a[ok], b[ok], d[ok], dist[ok], width[ok]
    d /= dist[:, None]
    cos_cone = 1.0 / np.sqrt(1.0 + friction_coef**2)
    # contact a's outward normal points away from b, b's away from a
    ok = ((nrm[a] * d).sum(1) <= -cos_cone) & ((nrm[b] * d).sum(1) >= cos_cone)
    a, b, width = a[ok], b[ok], width[ok]
    if len(a):
        # material between the contacts (a concave outline can face itself across a gap)
        f = np.array([0.25, 0.5, 0.75])
        q = np.rint(p[a][:, None, :] + f[None, :, None] * (p[b] - p[a])[:, None, :]).astype(np.int64)
        ok = mask[q[..., 0], q[..., 1]].all(1)
        a, b, width = a[ok], b[ok], width[ok]
    return np.stack([p[a], p[b]], axis=1), width


def _instance_of(scene, center: np.ndarray, radius: float) -> int:
    """The most frequent instance label near a centre (-1: none)."""
    near = np.linalg.norm(scene.points - center, axis=1) <= radius
    lab = scene.labels[near]
    lab = lab[lab >= 0]
    if lab.size == 0:
        return -1
    ids, counts = np.unique(lab, return_counts=True)
    return int(ids[np.argmax(counts)])


def sample_image_seeds(
    scene,
    centers: np.ndarray,
    *,
    crop_radius: float,
    instances: np.ndarray | None = None,
    n: int = 256,
    noise_deg: float = 15.0,
    rng: np.random.Generator | None = None,
    seed: int | None = 0,
    max_width: float = hand.MAX_OPENING,
    friction_coef: float = FRICTION_COEF,
    clearance: float = 0.005,
    depth_range: tuple[float, float] = DEPTH_RANGE,
) -> Seeds:
    """``n`` top-down antipodal seeds per crop from the top view of its object.

    scene: ``planners.scene.ObservedScene``; centers (K, 3) crop centres, world frame;
    instances: (K,) instance label per crop (-1 = unknown: the label most frequent near the
    centre is used when the scene has labels). Returns :class:`planners.seeds.Seeds` with
    ``antipodal_pairs`` (K,) the pairs found per crop.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected an integer >= 1, got {n!r}")
    if not (np.isfinite(noise_deg) and 0 <= noise_deg <= 90):
        raise ValueError(f"noise_deg: expected a standard deviation in [0, 90] degrees, got {noise_deg!r}")
    if not (np.isfinite(max_width) and 0.01 < max_width <= 1.0):
        raise ValueError(f"max_width: expected metres in (0.01, 1.0], got {max_width!r}")
    lo_d, hi_d = depth_range
    if not (0 <= lo_d <= hi_d <= 0.2):
        raise ValueError(f"depth_range: expected 0 <= lo <= hi <= 0.2 m, got {depth_range!r}")
    rng = rng if rng is not None else np.random.default_rng(seed)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    K = len(centers)
    u = np.asarray(scene.up, dtype=np.float64)
    e1 = _perp(u)
    e2 = np.cross(u, e1)
    has_plane = scene.plane is not None
    pn = scene.plane[:3] if has_plane else u
    pd = scene.plane[3] if has_plane else 0.0
    pts = scene.points.astype(np.float64)
    heights = scene.height(pts)
    above = heights > TABLE_BAND if has_plane else np.ones(len(pts), bool)
    floor = clearance + 0.002 if has_plane else -np.inf
    usable_width = max_width - WIDTH_MARGIN

    R = np.zeros((K, n, 3, 3))
    t = np.zeros((K, n, 3))
    w = np.full((K, n), np.nan)
    counts = np.zeros(K, dtype=np.int64)
    notes: list[str] = []

    def world(ab: np.ndarray, h: np.ndarray) -> np.ndarray:
        """in-plane coordinates (m, 2) + height above the plane (m,) -> world points (m, 3)."""
        base = ab[:, :1] * e1 + ab[:, 1:] * e2
        s = (h + pd - base @ pn) / float(u @ pn)
        return base + s[:, None] * u

    for k in range(K):
        sel = above & (np.linalg.norm(pts - centers[k], axis=1) <= crop_radius)
        inst = -1 if instances is None else int(instances[k])
        if inst < 0 and scene.has_labels:
            inst = _instance_of(scene, centers[k], 0.5 * crop_radius)
        if inst >= 0 and (sel & (scene.labels == inst)).any():
            sel &= scene.labels == inst
        P, H = pts[sel], heights[sel]
        if len(P) == 0:
            # nothing above the table: top-down poses at the centre so that CEM can start somewhere
            yaw = rng.uniform(0, 2 * np.pi, n)
            R[k] = top_down_frames(np.cos(yaw)[:, None] * e1 + np.sin(yaw)[:, None] * e2, u)
            t[k] = centers[k]
            notes.append(f"crop {k}: no object point above the table; seeded at the centre")
            continue
        ab = np.stack([P @ e1, P @ e2], axis=1)
        mask, hmap, origin, comp = top_view(ab, H)
        pairs, width = outline_pairs(mask, comp, max_width=usable_width, friction_coef=friction_coef, rng=rng)
        counts[k] = len(pairs)
        if len(pairs):
            pick = rng.choice(len(pairs), size=n, replace=len(pairs) < n)
            pp, ww = pairs[pick], width[pick]
        else:
            pp, ww, note = _fallback_pairs(mask, n, usable_width, rng)
            notes.append(f"crop {k}: no antipodal pair on the outline; {note}")
        if pp is None:
            idx = rng.integers(0, len(P), size=n)
            yaw = rng.uniform(0, 2 * np.pi, n)
            x = np.cos(yaw)[:, None] * e1 + np.sin(yaw)[:, None] * e2
            depth = rng.uniform(lo_d, hi_d, n)
            R[k] = top_down_frames(x, u)
            t[k] = world(ab[idx], np.maximum(H[idx] - depth, floor))
            continue
        hi_ij = np.array(hmap.shape) - 1
        ia = np.clip(np.rint(pp[:, 0]).astype(np.int64), 0, hi_ij)
        ib = np.clip(np.rint(pp[:, 1]).astype(np.int64), 0, hi_ij)
        h_top = np.fmin(hmap[ia[:, 0], ia[:, 1]], hmap[ib[:, 0], ib[:, 1]])
        h_top = np.where(np.isfinite(h_top), h_top, np.nanmax(hmap))
        depth = rng.uniform(lo_d, hi_d, n)
        mid = origin + (0.5 * (pp[:, 0] + pp[:, 1]) + 0.5) * PIXEL
        d2 = pp[:, 1] - pp[:, 0]
        d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
        R[k] = top_down_frames(d2[:, :1] * e1 + d2[:, 1:] * e2, u)
        t[k] = world(mid, np.maximum(h_top - depth, floor))
        w[k] = ww
    R = perturb_rotations(R, np.deg2rad(noise_deg), rng)
    return Seeds(R, t, w, counts, "; ".join(notes) or None)


def _fallback_pairs(mask: np.ndarray, n: int, max_width: float, rng: np.random.Generator):
    """No antipodal pair: grasp across the largest component's narrow principal axis when its
    extent there fits the opening. Returns (pairs (n, 2, 2), widths (n,), note) or (None, None, note)."""
    comp, m = ndimage.label(mask, structure=np.ones((3, 3)))
    if m == 0:
        return None, None, "seeded with random top-down grasps"
    sizes = ndimage.sum(mask, comp, index=np.arange(1, m + 1))
    ii, jj = np.nonzero(comp == 1 + int(np.argmax(sizes)))
    p = np.stack([ii, jj], 1).astype(np.float64)
    mu = p.mean(0)
    if len(p) >= 3:
        _, _, vt = np.linalg.svd(p - mu, full_matrices=False)
        minor = vt[-1]
    else:
        minor = np.array([1.0, 0.0])
    proj = (p - mu) @ minor
    width = (proj.max() - proj.min() + 1.0) * PIXEL
    if width > max_width:
        return None, None, f"its narrow side ({width * 1e3:.0f} mm) exceeds the opening; seeded with random top-down grasps"
    # jitter the line along the major axis within the middle half of the object
    major = np.array([-minor[1], minor[0]])
    along = (p - mu) @ major
    off = rng.uniform(0.25 * along.min(), 0.25 * along.max(), n) if np.ptp(along) > 0 else np.zeros(n)
    centre = mu + off[:, None] * major
    a = centre + proj.min() * minor
    b = centre + proj.max() * minor
    return np.stack([a, b], 1), np.full(n, width), "seeded across the outline's narrow principal axis"
