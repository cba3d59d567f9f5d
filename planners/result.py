"""Planner outputs: one :class:`Grasp` per returned pose, one :class:`PlanResult` per request.

Every pose is ``T_world_grasp`` (CONVENTIONS.md): columns of R are x = closing axis,
z = approach axis (hand -> object), and the translation is the TCP between the fingertips.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.pose import matrix_to_quat, rt_to_poses

__all__ = ["Grasp", "PlanResult", "grasps_from_arrays"]


@dataclass(frozen=True)
class Grasp:
    """One scored grasp.

    matrix: (4, 4) float64 ``T_world_grasp``; position: (3,) TCP in metres, world frame;
    quaternion: (4,) xyzw of the same rotation. ``score = quality * (1 - collision)``.
    ``crop`` is the index of the crop (in the encoded crops) the grasp was scored against;
    ``width`` the estimated opening in metres (None where no crop point lies between the fingers);
    ``index`` the row in the caller's candidate list (ranking only).
    """

    matrix: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    quality: float
    collision: float
    score: float
    crop: int
    width: float | None = None
    index: int | None = None

    def to_dict(self) -> dict:
        """JSON-able dict; the pose is given both ways, as the wire format allows both."""
        return {
            "matrix": self.matrix.tolist(),
            "position": self.position.tolist(),
            "quaternion": self.quaternion.tolist(),
            "quality": self.quality,
            "collision": self.collision,
            "score": self.score,
            "crop": self.crop,
            "width": self.width,
            "index": self.index,
        }


@dataclass
class PlanResult:
    """What a planner returns.

    grasps: best first over all crops (at most ``top_k``); per_crop: one best-first list per
    encoded crop (at most ``top_k`` each; empty where the crop had no admissible grasp);
    evaluations: candidates the network actually scored (inadmissible ones get zero quality
    without a forward pass, hence "up to" 1,536 per crop with paper defaults); candidates: all
    candidates generated or given, admissible or not; timings: seconds per phase;
    reason: why the result is empty or partial, else None; dropped: candidates that failed a test,
    by the first test they failed (``planners.admissibility.REASONS``), so "nothing admissible"
    can be told from "nothing good"; info: sampler, antipodal pairs and admissible seeds per crop,
    the scene tests applied and where the support plane came from.
    """

    grasps: list[Grasp] = field(default_factory=list)
    per_crop: list[list[Grasp]] = field(default_factory=list)
    evaluations: int = 0
    candidates: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    reason: str | None = None
    dropped: dict[str, int] = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "grasps": [g.to_dict() for g in self.grasps],
            "per_crop": [[g.to_dict() for g in gs] for gs in self.per_crop],
            "evaluations": int(self.evaluations),
            "candidates": int(self.candidates),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "reason": self.reason,
            "dropped": {k: int(v) for k, v in self.dropped.items()},
            "info": dict(self.info),
        }


def grasps_from_arrays(
    R: np.ndarray,
    t: np.ndarray,
    quality: np.ndarray,
    collision: np.ndarray,
    score: np.ndarray,
    crop: np.ndarray,
    width: np.ndarray | None = None,
    index: np.ndarray | None = None,
) -> list[Grasp]:
    """Build Grasps from (M,3,3), (M,3), quality/collision/score/crop (M,) [, (M,) width with
    NaN = unknown, (M,) index] in the given order. ``score`` is passed in, not recomputed, so that
    the order callers sorted by is the order the numbers show."""
    if len(R) == 0:
        return []
    T = rt_to_poses(R, t)
    q = matrix_to_quat(T[:, :3, :3])
    out = []
    for i in range(len(R)):
        w = None if width is None or not np.isfinite(width[i]) else float(width[i])
        out.append(
            Grasp(
                matrix=T[i],
                position=T[i, :3, 3].copy(),
                quaternion=q[i],
                quality=float(quality[i]),
                collision=float(collision[i]),
                score=float(score[i]),
                crop=int(crop[i]),
                width=w,
                index=None if index is None else int(index[i]),
            )
        )
    return out
