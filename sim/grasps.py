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
allowed, 25 % approach-based with collisions allowed (``SAMPLERS`` codes, stored in the data).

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
           "sample_antipodal_free", "sample_approach",
           "sample_object_grasps", "FRICTION_CONE"]

#: half-angle of the friction cone (rad): atan(0.4), a conservative plastic-on-rubber coefficient.
FRICTION_CONE = float(np.arctan(0.4))
#: contact depth inside the pads: deep enough not to grasp with the very tip edge.
DEPTH_RANGE = (0.005, FINGER_DEPTH - 0.01)
#: contacts lower than this (m above the table) lie on the resting face
TABLE_CLEARANCE = 0.003


class Sampler(IntEnum):
    ANTIPODAL_FREE = 0  # antipodal, kept only when collision-free
    ANTIPODAL_ANY = 1  # antipodal, collisions allowed
    APPROACH = 2  # approach-based, collisions allowed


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
    body = scene.bodies[instance]
    pts, nrm = surface_points(scene, instance, max(4 * n, 64), rng)
    centres, axes = [], []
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
    if not centres:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(centres)[:n], np.concatenate(axes)[:n]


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
    out: list[Pose] = []
    depths = np.linspace(DEPTH_RANGE[1], DEPTH_RANGE[0], 5)
    for _ in range(max_attempts):
        c, x = antipodal_contacts(scene, instance, 4 * (n - len(out)), rng)
        if not len(c):
            break
        R = _frames(x, rng)
        for i in range(len(c)):
            for dep in depths + rng.uniform(-0.003, 0.003):
                pose = Pose(R[i], c[i] + dep * R[i][:, 2])
                gripper.reset(pose)
                if not gripper.in_collision():
                    out.append(pose)
                    break
            if len(out) >= n:
                return out
    return out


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


def sample_object_grasps(scene: Scene, gripper: Gripper, instance: int, n: int, rng: np.random.Generator,
                         max_attempts: int = 6) -> list[GraspCandidate]:
    """The paper's mixture for one object: n/2 collision-free antipodal, n/4 antipodal (any), the
    rest approach-based. When too few collision-free antipodal grasps exist (a buried object),
    fewer are returned rather than padding with colliding ones, which would skew the 50 % share."""
    if n < 1:
        raise ValueError(f"n: expected >= 1, got {n}")
    n_free, n_any = n // 2, n // 4
    n_app = n - n_free - n_any
    free = sample_antipodal_free(scene, gripper, instance, n_free, rng, max_attempts)
    gripper.reset(Pose(np.eye(3), np.array([0.0, 0.0, 5.0])))
    anyp = sample_antipodal(scene, instance, n_any, rng)
    app = sample_approach(scene, instance, n_app, rng)
    return ([GraspCandidate(p, instance, Sampler.ANTIPODAL_FREE) for p in free]
            + [GraspCandidate(p, instance, Sampler.ANTIPODAL_ANY) for p in anyp]
            + [GraspCandidate(p, instance, Sampler.APPROACH) for p in app])
