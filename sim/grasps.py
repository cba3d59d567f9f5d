"""Grasp candidate samplers (Eppner et al. 2019, as the paper uses them) and the mixture.

* **antipodal**: a surface point p1 with outward normal n1 (from a ray cast at the object), a
  closing direction d inside the friction cone around -n1, and the opposite contact p2 found by
  casting back from p1 + 0.1 d towards p1: the first hit from outside is the far surface even
  when the object is a union of overlapping convex pieces (a ray leaving p1 through the inside
  would stop at an internal piece face). Accepted when the width fits the opening and n2 lies in
  the cone around +d. The approach axis is a random direction perpendicular to d.
* **approach**: a surface point p with normal n; the hand approaches along -n, rotated randomly
  about its approach axis, fingertips a random depth past p.

The paper's mixture per object: 50 % collision-free antipodal, 25 % antipodal with collisions
allowed, 25 % approach-based with collisions allowed (``Sampler`` codes, stored in the data), kept
per object by scaling the others to the collision-free grasps found (``sample_object_grasps``).

Data v2 adds the poses CEM asks about, without any network (``MIXES["v2"]``, ``near_misses``,
``cem_first_iteration``): collision-free antipodal grasps moved too shallow, too deep, sideways,
into the table, or turned out of the friction cone, and samples of the Gaussian CEM's first
iteration fits around the planner's seeds. They are labelled like every grasp (25 trials, a
collision is robustness 0): a near miss is a question, not a negative by assumption.

Frames: every grasp is ``T_world_grasp`` (CONVENTIONS.md: x closing, z approach, t = TCP midway
between the fingertips). The fingers' pads span ``t - FINGER_DEPTH z ... t``, so a grasp whose
contacts lie at depth ``delta`` has ``t = contact centre + delta z``.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from sim.gripper import FINGER_DEPTH, MAX_OPENING, Gripper
from sim.scene import Scene
from model.pose import Pose

__all__ = ["Sampler", "GraspCandidate", "surface_points", "antipodal_contacts", "sample_antipodal",
           "sample_antipodal_free", "sample_approach", "sample_object_grasps", "FRICTION_CONE", "MIXES",
           "NEAR_MISS", "DERIVED", "mix_shares", "mix_record", "apportion", "mixture_counts", "near_misses",
           "cem_first_iteration", "CEMShape", "observe", "table_gap"]

#: half-angle of the friction cone (rad): atan(0.4), a conservative plastic-on-rubber coefficient.
FRICTION_CONE = float(np.arctan(0.4))
#: contact depth inside the pads: deep enough not to grasp with the very tip edge.
DEPTH_RANGE = (0.005, FINGER_DEPTH - 0.01)
#: contacts lower than this (m above the table) lie on the resting face
TABLE_CLEARANCE = 0.003


class Sampler(IntEnum):
    """Stored per grasp (``sampler`` column); codes are fixed forever, new kinds get new codes."""

    ANTIPODAL_FREE = 0  # antipodal, kept only when collision-free
    ANTIPODAL_ANY = 1  # antipodal, collisions allowed
    APPROACH = 2  # approach-based, collisions allowed
    NEAR_SHALLOW = 3  # collision-free antipodal, contacts at the fingertip edge or beyond the tips
    NEAR_DEEP = 4  # collision-free antipodal, contacts 2-12 mm deeper (towards the palm)
    NEAR_SIDEWAYS = 5  # collision-free antipodal, shifted 1-4 cm across the approach
    NEAR_TABLE = 6  # collision-free antipodal, moved vertically to (mostly into) the table
    NEAR_ROTATED = 7  # collision-free antipodal turned just out of the friction cone, backed off
    CEM_GAUSSIAN = 8  # drawn from CEM's first-iteration Gaussian around the planner's seeds
    PLANNER_PICK = 9  # a planner's own top pick with a given network (sim.onpolicy: on-policy hard examples)


@dataclass(frozen=True)
class GraspCandidate:
    pose: Pose  # T_world_grasp
    instance: int  # object index in the scene spec
    sampler: Sampler


def _perp_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M,3) unit vectors -> two (M,3) unit vectors completing right-handed frames."""
    d = np.atleast_2d(d)
    a = np.where(np.abs(d[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    u = np.cross(d, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(d, u)


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _in_cone(axis: np.ndarray, half_angle: float, rng: np.random.Generator) -> np.ndarray:
    """(M,3) axes -> (M,3) directions uniform on the spherical cap of ``half_angle`` around each."""
    m = len(axis)
    cos_t = rng.uniform(np.cos(half_angle), 1.0, size=(m, 1))
    phi = rng.uniform(0, 2 * np.pi, size=(m, 1))
    u, v = _perp_basis(axis)
    s = np.sqrt(1 - cos_t ** 2)
    return cos_t * axis + s * (np.cos(phi) * u + np.sin(phi) * v)


def _frames(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(M,3) closing axes -> (M,3,3) rotations [x, z x x, z] with z uniform in the plane normal to x."""
    u, v = _perp_basis(x)
    th = rng.uniform(0, 2 * np.pi, size=(len(x), 1))
    z = np.cos(th) * u + np.sin(th) * v
    return np.stack([x, np.cross(z, x), z], axis=2)


def surface_points(scene: Scene, instance: int, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n`` visible-from-outside surface points (M,3) and outward normals (M,3), world frame,
    of object ``instance``: rays from a sphere around the object towards random interior points.
    Points shadowed by other objects or the table are not returned (they could not be grasped)."""
    body = scene.bodies[instance]
    lo, hi = body.aabb()
    c, r = (lo + hi) / 2, 0.5 * float(np.linalg.norm(hi - lo)) + 0.05
    dirs = _unit(rng, n)
    targets = c + (rng.uniform(-0.5, 0.5, size=(n, 3)) * (hi - lo))
    starts = targets + dirs * 2 * r
    hits = scene.world.ray_test_batch(starts, targets - dirs * 2 * r)
    pts, nrm = [], []
    for h in hits:
        if h[0] == body.uid:
            pts.append(h[3])
            nrm.append(h[4])
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    nrm = np.asarray(nrm)
    return np.asarray(pts), nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)


def antipodal_contacts(scene: Scene, instance: int, n: int, rng: np.random.Generator,
                       max_rays: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n`` antipodal contact pairs on object ``instance``: centres (M,3) and closing axes (M,3)."""
    c, x, _ = _antipodal_pairs(scene, instance, n, rng, max_rays)
    return c, x


def _antipodal_pairs(scene: Scene, instance: int, n: int, rng: np.random.Generator,
                     max_rays: int = 4000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``antipodal_contacts`` plus (M,3) the first contact's outward normal (the rotated near-miss
    kind needs it to leave that contact's friction cone)."""
    body = scene.bodies[instance]
    pts, nrm = surface_points(scene, instance, max(4 * n, 64), rng)
    centres, axes, normals = [], [], []
    tries = 0
    while sum(len(c) for c in centres) < n and len(pts) and tries < max_rays:
        batch = min(512, max_rays - tries)
        idx = rng.integers(len(pts), size=batch)
        tries += batch
        d = _in_cone(-nrm[idx], FRICTION_CONE, rng)
        p1 = pts[idx]
        hits = scene.world.ray_test_batch(p1 + d * 0.1, p1 - d * 0.002)
        uid = np.array([h[0] for h in hits])
        p2 = np.array([h[3] for h in hits])
        n2 = np.array([h[4] for h in hits])
        n2 /= np.maximum(np.linalg.norm(n2, axis=1, keepdims=True), 1e-12)
        width = np.einsum("ij,ij->i", p2 - p1, d)
        # A contact on the face resting on the table is unreachable (the far ray starts under the
        # table, whose plane a ray does not hit from below).
        ok = (uid == body.uid) & (width > 0.002) & (width < MAX_OPENING - 0.006) & \
            (np.einsum("ij,ij->i", n2, d) >= np.cos(FRICTION_CONE)) & (p2[:, 2] > TABLE_CLEARANCE) & \
            (p1[:, 2] > TABLE_CLEARANCE)
        centres.append(0.5 * (p1[ok] + p2[ok]))
        axes.append(d[ok])
        normals.append(nrm[idx][ok])
    if not centres:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(centres)[:n], np.concatenate(axes)[:n], np.concatenate(normals)[:n]


def sample_antipodal(scene: Scene, instance: int, n: int, rng: np.random.Generator) -> list[Pose]:
    """Up to ``n`` antipodal grasps on object ``instance``, contact depth uniform in ``DEPTH_RANGE``
    (collisions not checked)."""
    c, x = antipodal_contacts(scene, instance, n, rng)
    if not len(c):
        return []
    R = _frames(x, rng)
    t = c + rng.uniform(*DEPTH_RANGE, size=(len(c), 1)) * R[:, :, 2]
    return [Pose(R[i], t[i]) for i in range(len(c))]


def sample_antipodal_free(scene: Scene, gripper: Gripper, instance: int, n: int, rng: np.random.Generator,
                          max_attempts: int = 6) -> list[Pose]:
    """Up to ``n`` collision-free antipodal grasps: each candidate backs off from the deepest contact
    depth to the shallowest (GPD/VGN style) and is kept at the first depth where the open hand is
    free of the scene."""
    return _antipodal_free(scene, gripper, instance, n, rng, max_attempts)[0]


def _antipodal_free(scene: Scene, gripper: Gripper, instance: int, n: int, rng: np.random.Generator,
                    max_attempts: int) -> tuple[list[Pose], np.ndarray, np.ndarray]:
    """``sample_antipodal_free`` plus each grasp's contact centre (M,3) and first-contact outward
    normal (M,3): the near-miss kinds are defined relative to them."""
    out: list[Pose] = []
    cs, ns = [], []
    depths = np.linspace(DEPTH_RANGE[1], DEPTH_RANGE[0], 5)
    for _ in range(max_attempts):
        if len(out) >= n:
            break
        c, x, nrm = _antipodal_pairs(scene, instance, 4 * (n - len(out)), rng)
        if not len(c):
            break
        R = _frames(x, rng)
        for i in range(len(c)):
            for dep in depths + rng.uniform(-0.003, 0.003):
                pose = Pose(R[i], c[i] + dep * R[i][:, 2])
                gripper.reset(pose)
                if not gripper.in_collision():
                    out.append(pose)
                    cs.append(c[i])
                    ns.append(nrm[i])
                    break
            if len(out) >= n:
                break
    return out, np.reshape(cs, (-1, 3)), np.reshape(ns, (-1, 3))


def sample_approach(scene: Scene, instance: int, n: int, rng: np.random.Generator) -> list[Pose]:
    """``n`` approach-based grasps on object ``instance`` (fewer only if it shows no surface)."""
    pts, nrm = surface_points(scene, instance, max(2 * n, 32), rng)
    if not len(pts):
        return []
    idx = rng.integers(len(pts), size=n)
    z = -nrm[idx]
    u, v = _perp_basis(z)
    th = rng.uniform(0, 2 * np.pi, size=(n, 1))
    x = np.cos(th) * u + np.sin(th) * v
    R = np.stack([x, np.cross(z, x), z], axis=2)
    t = pts[idx] + rng.uniform(*DEPTH_RANGE, size=(n, 1)) * z
    return [Pose(R[i], t[i]) for i in range(n)]


# -- near-miss and CEM-shaped kinds (data v2, issue 12 item 3) ---------------------------------
#: contact depth (m behind the fingertips) of a too-shallow grasp: contacts at the fingertip edge
#: or up to 15 mm beyond the tips; the sampled range starts at 5 mm (less the 3 mm back-off jitter).
SHALLOW_DEPTH = (-0.015, 0.002)
#: how much deeper (m) than its base a too-deep grasp holds the contacts. Relative, because the
#: base already sits at the deepest collision-free level of the back-off (levels ~9 mm apart), so
#: the collision boundary lies within ~12 mm below it: an absolute depth past the pads (44-65 mm)
#: collided in 44 of 44 smoke-run grasps and 5-25 mm deeper in 97.5 % of 600 (collision checks on
#: the smoke-run scenes), which teaches only "palm in the object"; 2-12 mm straddles the boundary
#: (83 % collide).
DEEP_EXTRA = (0.002, 0.012)
#: sideways offset (m) in the gripper's x-y plane, uniform direction: along x a finger moves onto
#: the object, along y the pads (21 mm wide) slide off its edge.
SIDEWAYS_SHIFT = (0.01, 0.04)
#: signed gap (m) between the hand's collision meshes and the table after moving the grasp
#: vertically: mostly into it, the top 3 mm just above (inside the planner's 5 mm clearance).
TABLE_HEIGHT = (-0.010, 0.003)
#: bases for the table kind: grasps whose hand is at most this far above the table (a high grasp
#: pushed down would meet its own object first, which the deep kind already covers).
TABLE_BASE_MAX = 0.03
#: closing axis this far (rad) beyond the first contact's friction cone: just outside, where the
#: label turns. The base is tight (deepest free back-off level), so any turn tends to swing the
#: hand into something (a random turn 5-35 deg out collided in 89 % of the smoke run's grasps):
#: the turn is the smallest that leaves the cone, then the grasp backs off like the free sampler.
ROTATION_BEYOND = (float(np.radians(2.0)), float(np.radians(20.0)))
#: the planner's crop radius and seeds per crop (planners.cem.CEMParams, CONVENTIONS.md).
CEM_CROP_RADIUS = 0.1
CEM_SEEDS = 256
#: an instance with fewer visible points gets no crop in the planner (planners.crops).
CEM_MIN_POINTS = 20

NEAR_MISS = (Sampler.NEAR_SHALLOW, Sampler.NEAR_DEEP, Sampler.NEAR_SIDEWAYS, Sampler.NEAR_TABLE,
             Sampler.NEAR_ROTATED)
DERIVED = (*NEAR_MISS, Sampler.CEM_GAUSSIAN)

#: Per-object shares of each sampler. "paper": experiment.tex. "v2": 30 % of the paper's
#: collision-allowed and antipodal shares go to grasps near the ones CEM asks about (data/README.md
#: gives the reasons for each number).
MIXES: dict[str, dict[Sampler, float]] = {
    "paper": {Sampler.ANTIPODAL_FREE: 0.50, Sampler.ANTIPODAL_ANY: 0.25, Sampler.APPROACH: 0.25},
    "v2": {Sampler.ANTIPODAL_FREE: 0.40, Sampler.ANTIPODAL_ANY: 0.15, Sampler.APPROACH: 0.15,
           Sampler.NEAR_SHALLOW: 0.04, Sampler.NEAR_DEEP: 0.04, Sampler.NEAR_SIDEWAYS: 0.05,
           Sampler.NEAR_TABLE: 0.03, Sampler.NEAR_ROTATED: 0.04, Sampler.CEM_GAUSSIAN: 0.10},
}


def mix_shares(mix: str) -> dict[Sampler, float]:
    if mix not in MIXES:
        raise ValueError(f"mix: expected one of {sorted(MIXES)}, got {mix!r}")
    return dict(MIXES[mix])


def mix_record(mix: str) -> dict:
    """What a shard and a manifest store about the mix: its name and shares by sampler name."""
    return {"name": mix, "shares": {s.name.lower(): v for s, v in mix_shares(mix).items()}}


def apportion(total: int, shares: dict[Sampler, float]) -> dict[Sampler, int]:
    """Integer counts summing to ``total`` in proportion to ``shares`` (largest remainder; ties go
    to the later sampler: the paper mixture's n/2, n/4, rest, as before, whenever n % 4 is 0 or 2)."""
    keys = list(shares)
    w = np.array([shares[k] for k in keys], dtype=np.float64)
    if total <= 0 or w.sum() <= 0:
        return {k: 0 for k in keys}
    exact = total * w / w.sum()
    base = np.floor(exact + 1e-9).astype(int)
    rest = total - int(base.sum())
    order = sorted(range(len(keys)), key=lambda i: (-(exact[i] - base[i]).round(9), -i))
    for i in order[:rest]:
        base[i] += 1
    return {k: int(c) for k, c in zip(keys, base)}


def mixture_counts(shares: dict[Sampler, float], n: int, n_free: int | None = None) -> dict[Sampler, int]:
    """Counts per sampler for one object: ``apportion(n, shares)`` when the collision-free antipodal
    sampler found its share, else every other sampler scaled to the ``n_free`` it did find, so that
    the object keeps the mix's ratios (the paper's 50/25/25) with fewer grasps."""
    full = apportion(n, shares)
    want = full.get(Sampler.ANTIPODAL_FREE, 0)
    if n_free is None or n_free >= want or Sampler.ANTIPODAL_FREE not in shares:
        return full
    s_free = shares[Sampler.ANTIPODAL_FREE]
    others = {k: v for k, v in shares.items() if k != Sampler.ANTIPODAL_FREE}
    rest = int(round(n_free * (1.0 - s_free) / s_free))
    return {Sampler.ANTIPODAL_FREE: int(n_free), **apportion(rest, others)}


def table_gap(scene: Scene, gripper: Gripper, poses: list[Pose]) -> np.ndarray:
    """(M,) signed distance (m) between the open hand's collision meshes and the table at each
    grasp, negative when it penetrates. The meshes, not ``planners.hand``'s boxes: those
    over-approximate the palm's rounded ends by several mm. Leaves the hand at the last pose."""
    out = np.empty(len(poses))
    for i, p in enumerate(poses):
        gripper.reset(p)
        pts = scene.world.p.getClosestPoints(gripper.body.uid, scene.table.uid, 1.0)
        out[i] = min((c[8] for c in pts), default=1.0)
    return out


def near_misses(kind: Sampler, poses: list[Pose], centres: np.ndarray, normals: np.ndarray, k: int,
                rng: np.random.Generator, scene: Scene | None = None,
                gripper: Gripper | None = None) -> tuple[list[Pose], np.ndarray]:
    """``k`` grasps of near-miss ``kind`` derived from antipodal grasps ``poses`` (with their contact
    centres and first-contact outward normals, world frame). Returns the grasps and (k,) the index
    of the base grasp each came from. No trial runs here: the labels decide whether they still work.

    * NEAR_SHALLOW: same frame, contacts at a depth in ``SHALLOW_DEPTH`` (the fingertip edge or beyond).
    * NEAR_DEEP: same frame, contacts ``DEEP_EXTRA`` deeper than the base's.
    * NEAR_SIDEWAYS: translated ``SIDEWAYS_SHIFT`` m in the gripper's x-y plane, direction uniform.
    * NEAR_TABLE: translated vertically until the hand's ``table_gap`` is ``TABLE_HEIGHT`` (bases
      at most ``TABLE_BASE_MAX`` above the table when the object has any); needs ``scene`` and
      ``gripper``, and leaves the hand at the last base it measured.
    * NEAR_ROTATED: the base turned by the smallest rotation that puts its closing axis
      ``FRICTION_CONE`` + ``ROTATION_BEYOND`` away from the first contact's inward normal (in the
      plane of that normal and the base's closing axis), about the contact centre, which stays
      between the fingers; then backed off like ``sample_antipodal_free``: the first free of 4
      depths from the base's up to the shallowest sampled one (never deeper), else the base's.
      Needs ``scene`` and ``gripper`` like NEAR_TABLE.
    """
    if kind not in NEAR_MISS:
        raise ValueError(f"kind: expected one of {[s.name for s in NEAR_MISS]}, got {kind!r}")
    if k <= 0 or not poses:
        return [], np.zeros(0, dtype=np.int64)
    R = np.stack([p.R for p in poses])
    t = np.stack([p.t for p in poses])
    pool = np.arange(len(poses))
    if kind in (Sampler.NEAR_TABLE, Sampler.NEAR_ROTATED) and (scene is None or gripper is None):
        raise ValueError(f"scene: {kind.name} needs the scene and the gripper (collision queries)")
    if kind == Sampler.NEAR_TABLE:
        gap = table_gap(scene, gripper, poses)
        low = np.flatnonzero(gap <= TABLE_BASE_MAX)
        pool = low if len(low) else pool
    b = pool[rng.integers(len(pool), size=k)]
    R, t, c = R[b], t[b], np.asarray(centres)[b]
    z = R[:, :, 2]
    if kind == Sampler.NEAR_SHALLOW:
        t = c + rng.uniform(*SHALLOW_DEPTH, size=(k, 1)) * z
    elif kind == Sampler.NEAR_DEEP:
        depth = np.einsum("ij,ij->i", t - c, z)[:, None]
        t = c + (depth + rng.uniform(*DEEP_EXTRA, size=(k, 1))) * z
    elif kind == Sampler.NEAR_SIDEWAYS:
        phi = rng.uniform(0, 2 * np.pi, size=(k, 1))
        s = rng.uniform(*SIDEWAYS_SHIFT, size=(k, 1))
        t = t + s * (np.cos(phi) * R[:, :, 0] + np.sin(phi) * R[:, :, 1])
    elif kind == Sampler.NEAR_TABLE:
        # a vertical move changes the mesh-to-plane distance by exactly its length
        h = rng.uniform(*TABLE_HEIGHT, size=k)
        t = t.copy()
        t[:, 2] -= gap[b] - h
    else:  # NEAR_ROTATED
        from planners.seeds import axis_angle_to_matrix

        inward = -np.asarray(normals)[b]
        x = R[:, :, 0]
        cos_a = np.clip(np.einsum("ij,ij->i", x, inward), -1.0, 1.0)
        perp = x - cos_a[:, None] * inward
        ln = np.linalg.norm(perp, axis=1, keepdims=True)
        # a closing axis exactly along the normal leaves no direction to turn towards: any will do
        e = np.where(ln > 1e-9, perp / np.maximum(ln, 1e-12), _perp_basis(inward)[0])
        th = FRICTION_CONE + rng.uniform(*ROTATION_BEYOND, size=(k, 1))
        axis = np.cross(inward, e)  # turns inward towards e, i.e. x away from the normal
        turn = th[:, 0] - np.arccos(cos_a)
        R = axis_angle_to_matrix(axis * turn[:, None]) @ R  # R[:, :, 0] is now x_new
        depth0 = np.einsum("ij,ij->i", t - c, z)
        t = np.empty_like(t)
        for i in range(k):
            zi = R[i][:, 2]
            t[i] = c[i] + depth0[i] * zi
            for dep in np.linspace(depth0[i], min(depth0[i], DEPTH_RANGE[0]), 4):
                gripper.reset(Pose(R[i], c[i] + dep * zi))
                if not gripper.in_collision():
                    t[i] = c[i] + dep * zi
                    break
    return [Pose(R[i], t[i]) for i in range(k)], b


@dataclass
class CEMShape:
    """CEM's first iteration on one crop: the kept seeds (S,3,3), (S,3) and whether each passed the
    planner's tests (S,); every pose drawn from the Gaussian fitted to the elites, (D,3,3), (D,3),
    and whether the planner would score it (D,): tilt <= 45 deg, TCP within r_c, admissible;
    ``samples``: the first ones it would score, in draw order."""

    seed_rotations: np.ndarray
    seed_translations: np.ndarray
    admissible: np.ndarray
    drawn_rotations: np.ndarray
    drawn_translations: np.ndarray
    scored: np.ndarray
    samples: list[Pose]


def cem_first_iteration(observed, centre: np.ndarray, instance: int, k: int, rng: np.random.Generator,
                        n_seeds: int = CEM_SEEDS, n_draws: int | None = None) -> CEMShape:
    """Up to ``k`` poses that CEM's first iteration would ask the network about on the crop of
    ``instance`` (centred at ``centre``, world frame).

    The planner's own code throughout (CONVENTIONS.md "Planning"): ``planners.image_seeds`` draws
    ``SEED_OVERSAMPLE`` x ``n_seeds`` top-down antipodal seeds with the 15 deg noise on the
    observed scene (``observe``), the admissible ones are kept first (``planners.cem``'s
    ``seed_masks`` / ``admissible_seeds``, default ``AdmissibilityParams``, 45 deg tilt limit,
    r_c = 0.1 m) and ``planners.cem.cem_search`` runs one iteration of ``n_draws`` samples
    (default max(128, 16 k): 128 is one CEM round). The network's score is replaced by the
    admissibility test (1 admissible, 0 not), so the elites (top 25 %) are a random quarter of the
    admissible seeds and the Gaussian has their mean and spread in the standardised 9-D [t, r1, r2]
    space; samples come back to SO(3) by Gram-Schmidt. The planner scores only the samples that
    pass its tests (the others get quality 0 without the network), so only those are returned: a
    crop whose seeds turn every way (a cube's) gives a Gaussian over r1, r2 whose Gram-Schmidt
    samples often approach from the side or below, and those CEM never asks about. A trained
    network picks narrower elites inside this spread."""
    from planners.admissibility import AdmissibilityParams, pose_masks
    from planners.cem import SEED_OVERSAMPLE, CEMParams, admissible_seeds, cem_search, seed_masks
    from planners.image_seeds import sample_image_seeds

    centres = np.asarray(centre, dtype=np.float64).reshape(1, 3)
    up = np.asarray(observed.up, dtype=np.float64)
    adm = AdmissibilityParams()
    seeds = sample_image_seeds(observed, centres, crop_radius=CEM_CROP_RADIUS, instances=np.array([instance]),
                               n=n_seeds * SEED_OVERSAMPLE, noise_deg=15.0, rng=rng, clearance=adm.clearance)

    def masks_of(R, t, g):
        return pose_masks(R, t, g, centres, up=up, max_approach_deg=45.0, crop_radius=CEM_CROP_RADIUS,
                          scene=observed, params=adm)

    S = seeds.rotations.shape[1]
    ok = seed_masks(seeds, n_seeds, masks_of)["ok"].reshape(1, S)
    kept, _, cols = admissible_seeds(seeds, n_seeds, ok)
    kept_ok = np.take_along_axis(ok, cols, axis=1)[0]
    n_draws = n_draws if n_draws is not None else max(128, 16 * k)
    calls = []

    def score(R, t, g):
        calls.append(len(R))
        return kept_ok.astype(np.float64) if len(calls) == 1 else np.zeros(len(R))

    trace = cem_search(score, kept.rotations, kept.translations,
                       params=CEMParams(iterations=1, samples=max(n_draws, 2), seeds_per_crop=n_seeds), rng=rng)
    first = trace.round == 0
    Rd, td = trace.rotations[first], trace.translations[first]
    scored = masks_of(Rd, td, np.zeros(len(Rd), dtype=np.int64))["ok"]
    pick = np.flatnonzero(scored)[:max(k, 0)]
    return CEMShape(kept.rotations[0], kept.translations[0], kept_ok, Rd, td, scored,
                    [Pose(Rd[i], td[i]) for i in pick])


def observe(cloud) -> "object":
    """The planner's view of a rendered scene (``sim.world.CameraData``): its points and instance
    labels, the simulator's table plane z = 0 given (the planner would fit the same plane)."""
    from planners.scene import observe_scene

    return observe_scene(cloud.points, cloud.labels, plane=(0.0, 0.0, 1.0, 0.0))


def sample_object_grasps(scene: Scene, gripper: Gripper, instance: int, n: int, rng: np.random.Generator,
                         max_attempts: int = 24, mix: str = "paper", observed=None,
                         cloud=None) -> list[GraspCandidate]:
    """One object's candidates in the proportions of ``MIXES[mix]`` (n = the count when every
    sampler finds its share).

    Ratios hold per object: the collision-free antipodal sampler runs first and retries up to
    ``max_attempts`` rounds (4x the candidates still missing each); when it still falls short
    (in clutter about 1 % of antipodal candidates are collision-free), every other sampler is
    scaled to the number it found (``mixture_counts``) rather than padding with colliding grasps
    or keeping the others at full size, which gave data v1 35/32/33 instead of 50/25/25. Retrying
    is cheap next to labelling (data/README.md: ~0.07 CPU-s per extra collision-free grasp against
    ~0.5 s of trials), so the budget is 24 rounds, not 6.

    The derived kinds (``DERIVED``) start from this object's collision-free antipodal grasps.
    ``CEM_GAUSSIAN`` needs the scene as the planner sees it (``observed = observe(cloud)``;
    rendered here when not given) and a crop: at least ``CEM_MIN_POINTS`` visible points of the
    object; what it cannot fill (no crop, or too few samples the planner would score) goes to the
    near-miss kinds in their proportions."""
    if n < 1:
        raise ValueError(f"n: expected >= 1, got {n}")
    shares = mix_shares(mix)
    want = apportion(n, shares)
    free, centres, normals = _antipodal_free(scene, gripper, instance, want.get(Sampler.ANTIPODAL_FREE, 0), rng,
                                             max_attempts)
    counts = mixture_counts(shares, n, len(free))
    gripper.reset(_PARKED)
    out = [GraspCandidate(p, instance, Sampler.ANTIPODAL_FREE) for p in free]
    out += [GraspCandidate(p, instance, Sampler.ANTIPODAL_ANY)
            for p in (sample_antipodal(scene, instance, counts[Sampler.ANTIPODAL_ANY], rng)
                      if counts.get(Sampler.ANTIPODAL_ANY) else [])]
    out += [GraspCandidate(p, instance, Sampler.APPROACH)
            for p in (sample_approach(scene, instance, counts[Sampler.APPROACH], rng)
                      if counts.get(Sampler.APPROACH) else [])]
    cem: list[Pose] = []
    if counts.get(Sampler.CEM_GAUSSIAN):
        if observed is None:
            cloud = cloud if cloud is not None else scene.render()
            observed = observe(cloud)
        pts = (cloud.points if cloud is not None else observed.points)[
            (cloud.labels if cloud is not None else observed.labels) == instance]
        if len(pts) >= CEM_MIN_POINTS:
            centre = pts.astype(np.float64).mean(axis=0)  # the planner's crop centre (planners.crops)
            cem = cem_first_iteration(observed, centre, instance, counts[Sampler.CEM_GAUSSIAN], rng).samples
        short = counts[Sampler.CEM_GAUSSIAN] - len(cem)
        near = {s: shares[s] for s in NEAR_MISS if s in shares}
        if short and near:
            counts[Sampler.CEM_GAUSSIAN] = len(cem)
            for s, c in apportion(short, near).items():
                counts[s] += c
    for kind in NEAR_MISS:
        if counts.get(kind):
            poses, _ = near_misses(kind, free, centres, normals, counts[kind], rng, scene, gripper)
            out += [GraspCandidate(p, instance, kind) for p in poses]
    gripper.reset(_PARKED)  # out of the way of the next object's ray casts
    out += [GraspCandidate(p, instance, Sampler.CEM_GAUSSIAN) for p in cem]
    return out


#: where the hand waits while rays are cast at the scene
_PARKED = Pose(np.eye(3), np.array([0.0, 0.0, 5.0]))
