"""Typed results of the SDK (numpy arrays, float32 where the server sends float32)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["CropInfo", "Session", "SessionInfo", "Scores", "Grasp", "Plan", "ServerInfo"]


@dataclass(frozen=True)
class CropInfo:
    index: int
    center: np.ndarray  # (3,) metres, world frame
    n_points: int  # raw points within r_c

    @classmethod
    def from_wire(cls, d: dict) -> "CropInfo":
        return cls(int(d["index"]), np.asarray(d["center"], np.float64), int(d["n_points"]))


@dataclass
class Session:
    """A handle on a server session. It keeps the observation it was encoded from, so the client
    can encode it again when the server has expired or evicted the session (``reencodes`` counts)."""

    session_id: str
    crops: list[CropInfo]
    crop_source: str
    expires_in_s: float
    weights_id: str
    timings: dict[str, float] = field(default_factory=dict)
    observation: dict[str, Any] = field(default_factory=dict)  # depth frames: pixels, valid_pixels, points
    reencodes: int = 0
    _observation: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def n_crops(self) -> int:
        return len(self.crops)

    @property
    def centers(self) -> np.ndarray:
        return np.stack([c.center for c in self.crops]) if self.crops else np.zeros((0, 3))

    def _update(self, other: "Session") -> None:
        self.session_id, self.crops, self.crop_source = other.session_id, other.crops, other.crop_source
        self.expires_in_s, self.weights_id, self.timings = other.expires_in_s, other.weights_id, other.timings
        self.observation = other.observation


@dataclass(frozen=True)
class SessionInfo:
    session_id: str
    crops: list[CropInfo]
    crop_source: str
    up: np.ndarray
    bytes: int
    age_s: float
    idle_s: float
    expires_in_s: float
    weights_id: str
    plane: np.ndarray | None = None  # (4,) support plane [nx, ny, nz, d] the planners use
    plane_source: str = "none"  # given | fitted | lowest_point | none
    scene_points: int = 0  # points the server kept of the observation (voxel-downsampled)


@dataclass(frozen=True)
class Scores:
    """One row per pose, in request order."""

    quality: np.ndarray  # (M,) float32 robustness q
    collision: np.ndarray  # (M,) float32 collision probability c
    score: np.ndarray  # (M,) float32 q (1 - c)
    timings: dict[str, float]
    session_id: str
    admissible: np.ndarray | None = None  # (M,) bool, when ``admissibility`` was asked for
    rejected_by: list[str | None] | None = None  # (M,) first failed scene test (planners.admissibility.REASONS)

    def __len__(self) -> int:
        return len(self.score)


@dataclass(frozen=True)
class Grasp:
    matrix: np.ndarray  # (4, 4) T_world_grasp
    position: np.ndarray  # (3,)
    quaternion: np.ndarray  # (4,) xyzw
    quality: float
    collision: float
    score: float
    crop: int
    width: float | None = None
    index: int | None = None
    pre_grasp: np.ndarray | None = None  # (4, 4) T_world_pregrasp: the start of the straight approach

    @classmethod
    def from_wire(cls, d: dict) -> "Grasp":
        pre = d.get("pre_grasp")
        return cls(np.asarray(d["matrix"], np.float64), np.asarray(d["position"], np.float64),
                   np.asarray(d["quaternion"], np.float64), float(d["quality"]), float(d["collision"]),
                   float(d["score"]), int(d["crop"]), None if d.get("width") is None else float(d["width"]),
                   None if d.get("index") is None else int(d["index"]),
                   None if pre is None else np.asarray(pre, np.float64))


@dataclass(frozen=True)
class Plan:
    grasps: list[Grasp]  # best first
    method: str
    evaluations: int
    candidates: int
    reason: str | None
    timings: dict[str, float]
    session: Session | str  # the session planned on (a handle when the client encoded inline)
    dropped: dict[str, int] = field(default_factory=dict)  # candidates per first failed test
    seeds: dict[str, Any] = field(default_factory=dict)  # sampler, antipodal_pairs, admissible_seeds per crop
    plane: np.ndarray | None = None  # (4,) support plane the tests used
    plane_source: str = "none"
    target_crop: int | None = None  # the crop ``target`` restricted planning to

    @property
    def best(self) -> Grasp | None:
        return self.grasps[0] if self.grasps else None

    def __len__(self) -> int:
        return len(self.grasps)


@dataclass(frozen=True)
class ServerInfo:
    name: str
    version: str
    weights_id: str
    random_init: bool
    warning: str | None
    config: dict[str, Any]
    crop_radius: float
    n_points: int
    gripper: dict[str, Any]
    limits: dict[str, Any]
    transports: dict[str, str]
    auth: bool
    #: how scoring precision was chosen (service's PrecisionInfo: ``precision`` is what it serves);
    #: None from a server that does not say
    precision: dict[str, Any] | None = None
