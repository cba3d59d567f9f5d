"""Did the object move, or did the hand hit it where it lay? Three checks on replay logs behind
clients/replay/RESULTS.md U (the cell's household collisions are objects still moving):

* ``sweep``: for every isolated collision, the placed hand swept along its straight approach in
  1 mm steps, kinematically (no physics): the smallest distance to anything. Positive all the way
  means the straight path was free for the scene as observed.
* ``trajectory``: how one episode's objects move from their stored pose, every 0.5 s for 4 s.
* ``attempts``: for every attempt of cluttered logs, the world as the cell left it (earlier grasps
  replayed, velocities kept), stepped for the approach's 0.25 s: how far the objects move, against
  the attempt's outcome.

    python -m bench.scene_motion sweep runs/t/force/hh/equigqnet
    python -m bench.scene_motion trajectory runs/t/force/hh/equigqnet --match tomato_soup_can-003
    python -m bench.scene_motion attempts runs/u1/hh/equigqnet
"""
from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

APPROACH_S = 0.25  # the cell's 5 cm approach at 0.2 m/s


def sweep(logs) -> list[dict]:
    from clients.replay.episode import attempt_cells
    from model.pose import Pose
    from sim.trial import PREGRASP_BACKOFF

    rows = []
    for log in logs:
        if log["kind"] != "isolated":
            continue
        for _, att, cell, _, _ in attempt_cells(log):
            if att["outcome"] != "collision":
                continue
            g, p = cell.gripper, cell.scene.world.p
            T = Pose.from_matrix(np.asarray(att["grasp"], np.float64))
            dists = []
            for s in np.arange(0.0, PREGRASP_BACKOFF + 1e-9, 0.001):
                g.reset(T @ Pose(np.eye(3), np.array([0.0, 0.0, -s])))
                near = [c[8] for b in cell.scene.world.bodies.values() if b.uid != g.body.uid
                        for c in p.getClosestPoints(g.body.uid, b.uid, 0.005)]
                dists.append(min(near) if near else np.inf)
            rows.append({"episode": log["episode"], "min_mm": round(1e3 * min(dists), 2),
                         "at_grasp_mm": round(1e3 * dists[0], 2)})
    return rows


def trajectory(log, seconds: float = 4.0, every: float = 0.5) -> list[dict]:
    from clients.replay.episode import _log_cell

    cell = _log_cell(log)
    try:
        w, b = cell.scene.world, cell.scene.bodies[0]
        p0 = np.asarray(b.pos_quat()[0])
        out = []
        for k in range(int(round(seconds / every))):
            w.step(int(round(every / w.time_step)))
            lin, ang = b.velocity()
            out.append({"t_s": round((k + 1) * every, 2), "moved_mm": round(1e3 * float(np.linalg.norm(b.pos_quat()[0] - p0)), 1),
                        "speed_mm_s": round(1e3 * float(np.linalg.norm(lin)), 1), "spin_rad_s": round(float(np.linalg.norm(ang)), 2)})
        return out
    finally:
        cell.close()


def attempts(logs) -> list[dict]:
    from clients.replay.episode import attempt_cells
    from sim.scene import body_drift

    rows = []
    for log in logs:
        if log["kind"] != "cluttered":
            continue
        for k, att, cell, _, _ in attempt_cells(log):
            live = [b for b in cell.scene.bodies if b.pos_quat()[0][2] > -1.0]  # removed ones are parked below
            d = float(body_drift(cell.scene.world, live, APPROACH_S).max(initial=0.0))
            rows.append({"episode": log["episode"], "attempt": k, "outcome": att["outcome"], "drift_mm": round(1e3 * d, 2)})
    return rows


def main() -> None:
    from clients.replay.report import load_logs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("check", choices=["sweep", "trajectory", "attempts"])
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--match", default="", help="trajectory: episodes whose id contains this")
    a = ap.parse_args()
    logs = load_logs(a.logs)
    if a.check == "sweep":
        for r in sweep(logs):
            print(f"{r['episode']}: straight approach free by {r['min_mm']} mm (at the grasp {r['at_grasp_mm']} mm)")
    elif a.check == "trajectory":
        for log in [lg for lg in logs if a.match in lg["episode"]]:
            print(log["episode"])
            for r in trajectory(log):
                print(f"  t = {r['t_s']} s: moved {r['moved_mm']} mm, {r['speed_mm_s']} mm/s, {r['spin_rad_s']} rad/s")
    else:
        rows = attempts(logs)
        for label, lo, hi in (("≤ 0.5 mm", -1.0, 0.5), ("> 0.5 mm", 0.5, np.inf)):
            sel = [r for r in rows if lo < r["drift_mm"] <= hi]
            print(f"drift {label}: {len(sel)} attempts, {dict(Counter(r['outcome'] for r in sel))}")


if __name__ == "__main__":
    main()
