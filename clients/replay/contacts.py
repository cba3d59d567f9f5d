"""What the hand hit, and what a grown finger would have seen, for the picks of replay logs.

A collision in the cell says only that the approach touched something. To decide what to change
(the planner's margins, the network, the labels) one needs which link touched which body, whether
the grasp pose itself is in collision (what the dataset labels) or only the approach, and whether
the camera saw the surface that was hit. ``hand_contacts`` answers that per collision attempt by
rebuilding the attempt's scene (``clients.replay.episode.attempt_cells``, as
``clients.replay.label`` does) and driving the open hand along its approach until the first contact.

``margin_counts`` counts, for every executed pick, the observed points inside the swept fingers
grown by each margin (``planners.admissibility.grown_fingers``), so that a margin can be chosen on
validation logs by what it would have rejected per outcome.
"""
from __future__ import annotations

from collections import Counter, defaultdict
from typing import Any, Iterable

import numpy as np

__all__ = ["hand_contacts", "margin_counts", "margin_markdown"]


def hand_contacts(logs: Iterable[dict[str, Any]], object_set=None) -> list[dict[str, Any]]:
    """One row per attempt whose cell outcome was ``collision``: ``at_grasp`` (the open hand at the
    grasp pose already intersects the scene: the dataset's collision label), ``stopped_mm`` (how far
    before the grasp the approach touched; None when the pre-grasp pose itself collides),
    ``hits`` {"link/body": count} with body ``object`` or ``table``, and ``seen_mm``: the distance
    from the contact to the nearest observed point (small: the camera saw what was hit);
    ``gap_mm``: the smallest of the contacts' signed distances (PyBullet's ``contactDistance``:
    negative = penetration; positive = the approach stopped on a contact point Bullet made within
    its contact threshold, before the surfaces met); ``visual_mm``: from the contact point on the
    object to the object's rendered (visual) mesh, None for table contacts (large: the fingers hit
    collision geometry the camera does not render). Then the hand goes on to the grasp without
    stopping: ``force_n``, the largest summed normal force on the hand on the way (0: the stop was
    on speculative contact points only, which the ``force`` approach rule passes), ``moved_mm``,
    how far the most displaced body moved, and ``then``, the outcome of closing and lifting there."""
    from scipy.spatial import cKDTree

    from clients.replay.episode import attempt_cells
    from model.pose import Pose
    from sim.trial import PREGRASP_BACKOFF, close_and_lift

    rows = []
    for log in logs:
        for k, att, cell, points, _ in attempt_cells(log, object_set):
            if att.get("outcome") != "collision":
                continue
            g, p = cell.gripper, cell.scene.world.p
            T = Pose.from_matrix(np.asarray(att["grasp"], np.float64))
            g.reset(T)
            at_grasp = g.in_collision()
            g.reset(T @ Pose(np.eye(3), np.array([0.0, 0.0, -PREGRASP_BACKOFF])))
            stopped = None
            if g.in_collision():
                contacts = [c for b in cell.scene.world.bodies.values() if b.uid != g.body.uid
                            for c in p.getClosestPoints(g.body.uid, b.uid, 0.0)]
            else:
                g.move_linear(T, speed=0.2, abort_on_contact=True)
                contacts = p.getContactPoints(bodyA=g.body.uid)
                stopped = float(np.dot(T.t - g.T_world_tcp.t, T.R[:, 2]))
            objects = {b.uid: b for b in cell.scene.bodies}
            hits = Counter()
            for c in contacts:
                link = p.getJointInfo(g.body.uid, c[3])[12].decode() if c[3] >= 0 else "palm"
                hits[f"{link}/{'object' if c[2] in objects else 'table'}"] += 1
            seen = cKDTree(points).query(np.asarray([c[6] for c in contacts]))[0] if contacts else []
            gap = min((float(c[8]) for c in contacts), default=None)
            # where on the object it hit, measured to the mesh the camera renders
            vis = [float(objects[c[2]].visual_distance(c[6])[0]) for c in contacts if c[2] in objects]
            row = {"episode": log["episode"], "attempt": k, "at_grasp": bool(at_grasp),
                   "stopped_mm": None if stopped is None else round(1e3 * stopped, 1), "hits": dict(hits),
                   "seen_mm": round(1e3 * float(np.min(seen)), 1) if len(seen) else None,
                   "gap_mm": None if gap is None else round(1e3 * gap, 2),
                   "visual_mm": round(1e3 * min(vis), 1) if vis else None,
                   "force_n": None, "moved_mm": None, "then": None}
            if stopped is not None:
                # on from where it stopped, as a hand that did not stop would go
                rec = [(c[8], c[9]) for c in contacts]
                before = [np.asarray(b.pos_quat()[0]) for b in cell.scene.bodies]
                g.move_linear(T, speed=0.2, record=rec)
                row["force_n"] = round(max(f for _, f in rec), 2)
                row["moved_mm"] = round(1e3 * max(float(np.linalg.norm(np.asarray(b.pos_quat()[0]) - x))
                                                  for b, x in zip(cell.scene.bodies, before)), 2)
                row["then"] = close_and_lift(cell.scene, g, None).outcome.name.lower()
            rows.append(row)
    return rows


def margin_counts(logs: Iterable[dict[str, Any]], margins: Iterable[float], object_set=None
                  ) -> dict[str, np.ndarray]:
    """{cell outcome: (picks, len(margins)) int array}: observed points (scene voxel cloud, above the
    table's clearance, as the admissibility test sees them) inside the two swept fingers grown by
    each margin, for every executed pick of the logs."""
    from clients.replay.episode import attempt_cells
    from planners import hand
    from planners.admissibility import AdmissibilityParams, _box_arrays, _in_box, grown_fingers
    from planners.scene import observe_scene

    margins = [float(m) for m in margins]
    lo, hi = _box_arrays(hand.swept_boxes(hand.MAX_OPENING, AdmissibilityParams().pre_grasp))
    out: dict[str, list] = defaultdict(list)
    for log in logs:
        for _, att, _, points, labels in attempt_cells(log, object_set):
            plane = att["encode"]["request"].get("plane") or log["config"].get("plane")
            scene = observe_scene(points, labels, plane=plane)
            pts, _, tree = scene.cloud(AdmissibilityParams().clearance if scene.plane is not None else None)
            T = np.asarray(att["grasp"], np.float64)
            R, t = T[None, :3, :3], T[None, :3, 3]
            row = []
            for m in margins:
                g_lo, g_hi = grown_fingers(lo, hi, m)
                row.append(sum(len(_in_box(pts, R, t, g_lo[f], g_hi[f], tree)[0]) for f in range(2)))
            out[att["outcome"]].append(row)
    return {k: np.asarray(v, dtype=np.int64).reshape(-1, len(margins)) for k, v in out.items()}


def margin_markdown(counts: dict[str, np.ndarray], margins: Iterable[float], max_points: int | None = None) -> str:
    """Per outcome, the share of picks a margin would reject (more than ``max_points`` points in the
    grown fingers; default the admissibility's ``max_hand_points``)."""
    from planners.admissibility import AdmissibilityParams

    lim = AdmissibilityParams().max_hand_points if max_points is None else int(max_points)
    margins = [float(m) for m in margins]
    lines = ["| outcome (picks) | " + " | ".join(f"{1e3 * m:g} mm" for m in margins) + " |",
             "|---|" + "---|" * len(margins)]
    for outcome, a in sorted(counts.items(), key=lambda kv: -len(kv[1])):
        lines.append(f"| {outcome} ({len(a)}) | " + " | ".join(f"{100 * np.mean(a[:, j] > lim):.0f} %"
                                                              for j in range(len(margins))) + " |")
    return "\n".join(lines)
