"""The session viewer's page for a logged episode (``equigq replay view``, ``replay run --viewer``).

One viewer, not two: the page is the live view's (``service/viewer.html``, filled by
``service.viewer``'s pure functions), holding one observation per attempt instead of one per
session: the cloud the cell sent, reduced to the 3 mm voxel copy the session held
(``planners.scene``, as the service's ``/encode`` does), its instance labels, the crop spheres the
service answered with, the plan's grasps best first (the best is the one executed) and the
attempt's outcome. Arrow keys or the page's buttons step through the attempts.

Only numpy and the stdlib are needed: ``service.viewer`` imports neither the app, nor torch, nor
``sim``. A log written with ``store_clouds=False`` holds no clouds; they are re-rendered from the
logged scene spec with the simulator (and checked against the logged digests), like ``resend``.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["attempt_clouds", "episode_page_data_from_log", "episode_page", "write_episode_page",
           "DEFAULT_CROP_RADIUS"]

#: r_c of logs written before the harness logged the server's (``/info``'s ``crop_radius``): the
#: paper's 0.1 m, the default of every shipped model config.
DEFAULT_CROP_RADIUS = 0.1


def attempt_clouds(log: dict[str, Any], object_set=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(points (N, 3) float32, labels (N,)) the cell sent at each attempt: from the log, else
    re-rendered by replaying the logged grasps in the simulator (digest-checked)."""
    atts = log["attempts"]
    if all("points" in a["encode"]["request"] for a in atts):
        return [(np.asarray(a["encode"]["request"]["points"], np.float32),
                 np.asarray(a["encode"]["request"]["labels"])) for a in atts]
    from clients.replay.episode import ReplayMismatch, _log_cell, cloud_digest

    cell = _log_cell(log, object_set)
    out = []
    try:
        for att in atts:
            points, labels = cell.observe()
            if cloud_digest(points, labels) != att["cloud_sha256"]:
                raise ReplayMismatch(f"{log['episode']} attempt {att['index']}: re-rendered cloud differs from the log")
            out.append((points, labels))
            if att["grasp"] is not None:
                cell.execute(np.asarray(att["grasp"], np.float64))
    finally:
        cell.close()
    return out


def _attempt_frame(att: dict[str, Any], points, labels, crop_radius: float, max_points: int) -> dict[str, Any]:
    from planners.scene import SCENE_VOXEL, voxel_downsample
    from service.viewer import view_frame

    req = att["encode"]["request"]
    # what the session held: the service's observe_scene voxel copy of the uploaded cloud
    vp, vl = voxel_downsample(np.asarray(points, np.float64), np.asarray(labels), SCENE_VOXEL)
    pl = att["plan"]["response"]
    grasps = pl["grasps"]
    meta = {"outcome": att["outcome"], "lifted": len(att.get("lifted") or []),
            "reason": pl.get("reason") if not grasps else None}
    return {**view_frame(vp, vl, [c["center"] for c in att["encode"]["response"]["crops"]], crop_radius,
                         matrices=[g["matrix"] for g in grasps], scores=[g["score"] for g in grasps],
                         crops=[g["crop"] for g in grasps], plan={"method": pl["method"], "target_crop": None},
                         plane=req.get("plane"), max_points=max_points),
            "meta": meta, "session_id": att["encode"]["response"].get("session_id")}


def episode_page_data_from_log(log: dict[str, Any], attempt: int = 0, object_set=None) -> dict[str, Any]:
    """The page's data for one logged episode (``service.viewer.episode_page_data``), showing
    attempt ``attempt`` first."""
    from service.viewer import MAX_VIEW_POINTS, episode_page_data

    atts = log["attempts"]
    if not atts:
        raise ValueError(f"{log['episode']}: the episode has no attempts (end {log['end']!r}), nothing to show")
    if not 0 <= attempt < len(atts):
        raise IndexError(f"attempt {attempt}: episode {log['episode']} has {len(atts)} attempt(s), 0..{len(atts) - 1}")
    r_c = float(log["server"].get("crop_radius", DEFAULT_CROP_RADIUS))
    per_frame = max(MAX_VIEW_POINTS // len(atts), 5_000)  # the page stays ~1 MB however many attempts
    frames = [_attempt_frame(a, p, lab, r_c, per_frame)
              for a, (p, lab) in zip(atts, attempt_clouds(log, object_set))]
    ev = log.get("evaluator") or log["server"]["name"]
    episode = {"episode": log["episode"], "evaluator": ev, "planner": log["config"]["planner"]["method"],
               "end": log["end"], "removed": f"{log['removed']}/{log['initial_objects']}"}
    return episode_page_data(frames, episode, start=attempt)


def episode_page(log: dict[str, Any], attempt: int = 0, object_set=None) -> str:
    """The self-contained HTML page (no external request) of one logged episode."""
    from service.viewer import render_page

    data = episode_page_data_from_log(log, attempt, object_set)
    # a file has no CSP header to pair with; a nonce fixed by the content keeps the page reproducible
    nonce = hashlib.sha256(repr((log["episode"], log["seed"], attempt)).encode()).hexdigest()[:16]
    return render_page(data, nonce)


def write_episode_page(log: dict[str, Any], out: str | Path, attempt: int = 0, object_set=None) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(episode_page(log, attempt, object_set), encoding="utf-8")
    tmp.replace(out)
    return out
