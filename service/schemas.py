"""Request and response schemas, named by role. Array fields are numpy arrays inside the service.

Arrays arrive as nested JSON lists or as msgpack ndarray maps (``clients/wire.py``); both go
straight to numpy (no per-element pydantic validation, which would cost more than scoring). The
per-deployment limits (points per cloud, poses per request) come from the validation context
``{"settings": Settings}`` so one schema serves every configuration.
"""
from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (BaseModel, ConfigDict, Field, PlainSerializer, PlainValidator, PrivateAttr,
                      ValidationInfo, WithJsonSchema, model_validator)

from model.pose import as_points, check_translations, poses_to_rt, quat_to_matrix

__all__ = [
    "EncodeRequest", "EncodeResponse", "CropPublic", "SessionPublic", "ScoreRequest", "ScoreResponse",
    "CEMParamsPublic", "AdmissibilityPublic", "PlanRequest", "PlanResponse", "GraspPublic", "InfoResponse", "HealthResponse",
    "ReadyResponse", "PrecisionInfo", "ErrorResponse", "Timings", "ViewTokenResponse",
]


def _limit(info: ValidationInfo, name: str, default: int) -> int:
    s = (info.context or {}).get("settings")
    return int(getattr(s, name, default)) if s is not None else default


def _as_float_array(v: Any, field: str) -> np.ndarray:
    if isinstance(v, np.ndarray):
        if v.dtype.kind not in "fiu":
            raise ValueError(f"{field}: expected numbers, got dtype {v.dtype}")
        return v.astype(np.float64, copy=False)
    try:
        return np.asarray(v, dtype=np.float64)
    except OverflowError:
        # a JSON integer beyond float range (e.g. 1 followed by 400 zeros)
        raise ValueError(f"{field}: a number is too large for a float (|x| > 1.8e308)") from None
    except (ValueError, TypeError) as e:
        raise ValueError(f"{field}: expected a rectangular array of numbers ({e})") from None


#: Largest |coordinate| (metres) of points, centres, positions and plane offsets. Finite is not
#: enough: a cloud spanning 1e30 m makes Open3D's voxel grid refuse it (a RuntimeError, a 500) and
#: overflows the int64 voxel keys of the scene copy; 1 km is far beyond any robot cell and keeps
#: every voxel index (2 km / 3 mm per axis) exact.
MAX_COORD_M = 1000.0


def _bounded(a: np.ndarray, field: str) -> np.ndarray:
    """``a`` (rows of coordinates) when every value is within ±MAX_COORD_M; else the first bad row."""
    flat = np.abs(a.reshape(len(a), -1)) if a.ndim > 1 else np.abs(a)[:, None]
    bad = np.flatnonzero((flat > MAX_COORD_M).any(axis=1))
    if bad.size:
        raise ValueError(f"{field}[{int(bad[0])}]: coordinates beyond ±{MAX_COORD_M:g} m")
    return a


def _points(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _as_float_array(v, info.field_name)
    limit = _limit(info, "max_points", 200_000)
    if a.ndim == 2 and len(a) > limit:
        raise ValueError(f"{info.field_name}: {len(a)} points exceed the limit of {limit}")
    return _bounded(as_points(a, info.field_name, min_count=1), info.field_name)


def _centers(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _as_float_array(v, info.field_name)
    limit = _limit(info, "max_crops", 32)
    if a.ndim == 2 and len(a) > limit:
        raise ValueError(f"{info.field_name}: {len(a)} centres exceed the limit of {limit} crops")
    return _bounded(as_points(a, info.field_name, min_count=1), info.field_name)


def _labels(v: Any, info: ValidationInfo) -> np.ndarray:
    a = np.asarray(v)
    if a.ndim != 1:
        raise ValueError(f"{info.field_name}: expected shape (N,), got {a.shape}")
    if a.size and a.dtype.kind == "f":
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise ValueError(f"{info.field_name}: instance ids must be integers")
    elif a.size and a.dtype.kind not in "iu":
        raise ValueError(f"{info.field_name}: instance ids must be integers, got dtype {a.dtype}")
    return a.astype(np.int64)


def _pose_rows(v: Any, info: ValidationInfo, width: tuple[int, ...]) -> np.ndarray:
    a = _as_float_array(v, info.field_name)
    limit = _limit(info, "max_poses", 20_000)
    if a.ndim >= 1 and len(a) > limit:
        raise ValueError(f"{info.field_name}: {len(a)} poses exceed the limit of {limit}")
    if a.size == 0:
        raise ValueError(f"{info.field_name}: expected at least one pose, got 0")
    if a.ndim != 1 + len(width) or a.shape[1:] != width:
        raise ValueError(f"{info.field_name}: expected shape (M, {', '.join(map(str, width))}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        i = int(np.flatnonzero(~np.isfinite(a.reshape(len(a), -1)).all(axis=1))[0])
        raise ValueError(f"{info.field_name}[{i}]: contains NaN or inf")
    # translations only: a rotation block holds unit-scale numbers that the orthonormality test checks
    _bounded(a[:, :3, 3] if width == (4, 4) else a if width == (3,) else a[:, :0], info.field_name)
    return a


def _serialise(a: np.ndarray) -> list:
    return np.asarray(a).tolist()


def _array_type(validator, schema: dict[str, Any]):
    return Annotated[np.ndarray, PlainValidator(validator), PlainSerializer(_serialise, when_used="json"),
                     WithJsonSchema(schema)]


def _nested(depth: int, inner: dict[str, Any]) -> dict[str, Any]:
    s = inner
    for _ in range(depth):
        s = {"type": "array", "items": s}
    return s


def _rows(*widths: int) -> dict[str, Any]:
    """At least one row of fixed ``widths``: the shape the validators enforce, stated in the OpenAPI so
    that clients (and schemathesis) know that points are (N, 3) and poses (M, 4, 4)."""
    s: dict[str, Any] = _NUM
    for w in reversed(widths):
        s = {"type": "array", "items": s, "minItems": w, "maxItems": w}
    return {"type": "array", "items": s, "minItems": 1}


_NUM = {"type": "number"}
Points = _array_type(_points, _rows(3))
Centers = _array_type(_centers, _rows(3))
Labels = _array_type(_labels, _nested(1, {"type": "integer"}))
Poses = _array_type(lambda v, i: _pose_rows(v, i, (4, 4)), _rows(4, 4))
Positions = _array_type(lambda v, i: _pose_rows(v, i, (3,)), _rows(3))
Quaternions = _array_type(lambda v, i: _pose_rows(v, i, (4,)), _rows(4))
FloatArray = _array_type(lambda v, i: np.asarray(v, np.float32), _nested(1, _NUM))
Matrix = _array_type(lambda v, i: np.asarray(v, np.float64), _nested(2, _NUM))
Vector = _array_type(lambda v, i: np.asarray(v, np.float64), _nested(1, _NUM))


def _crop_sel(v: Any, info: ValidationInfo) -> int | np.ndarray | None:
    if v is None:
        return None
    if isinstance(v, bool):
        raise ValueError(f"{info.field_name}: expected an integer crop index or a list of them")
    if isinstance(v, (int, np.integer)):
        return int(v)
    a = np.asarray(v)
    if a.ndim != 1 or (a.size and a.dtype.kind not in "iu"):
        raise ValueError(f"{info.field_name}: expected an integer crop index or a list of them, got {a.shape} {a.dtype}")
    return a.astype(np.int64)


CropSel = Annotated[int | np.ndarray | None, PlainValidator(_crop_sel),
                    PlainSerializer(lambda v: v.tolist() if isinstance(v, np.ndarray) else v, when_used="json"),
                    WithJsonSchema({"anyOf": [{"type": "integer"}, {"type": "array", "items": {"type": "integer"}},
                                              {"type": "null"}]})]
Vec3 = Annotated[tuple[float, float, float], Field(description="3-vector")]


def _plane(v: Any, info: ValidationInfo) -> np.ndarray:
    from planners.scene import check_plane

    p = check_plane(_as_float_array(v, info.field_name), info.field_name)
    if abs(p[3]) > MAX_COORD_M:
        raise ValueError(f"{info.field_name}: offset d = {p[3]:g} m is beyond ±{MAX_COORD_M:g} m")
    return p


Plane = _array_type(_plane, {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 4})


def _viewpoint(v: Any, info: ValidationInfo) -> np.ndarray:
    from planners.scene import check_viewpoint

    p = check_viewpoint(_as_float_array(v, info.field_name), info.field_name)
    if np.abs(p).max() > MAX_COORD_M:
        raise ValueError(f"{info.field_name}: coordinates beyond ±{MAX_COORD_M:g} m")
    return p


Viewpoint = _array_type(_viewpoint, {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3})


def _image(v: Any, info: ValidationInfo) -> np.ndarray:
    """An H x W array kept in its own dtype (uint16 depth stays integer until scaled; a float32
    frame stays float32, so it back-projects bit for bit like the simulator's)."""
    name = info.field_name
    if isinstance(v, np.ndarray):
        a = v
    else:
        try:
            a = np.asarray(v)
        except (ValueError, TypeError, OverflowError) as e:
            raise ValueError(f"{name}: expected an H x W array of numbers ({e})") from None
    if a.dtype.kind not in "fiub" or a.ndim != 2:
        raise ValueError(f"{name}: expected an H x W array of numbers, got dtype {a.dtype} shape {a.shape}")
    return a


def _box(v: Any, info: ValidationInfo) -> np.ndarray:
    from planners.camera import check_box

    return check_box(_as_float_array(v, info.field_name), info.field_name)


def _fixed(shape: tuple[int, ...]):
    def check(v: Any, info: ValidationInfo) -> np.ndarray:
        a = _as_float_array(v, info.field_name)
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise ValueError(f"{info.field_name}: expected a finite {'x'.join(map(str, shape))} matrix, got shape {a.shape}")
        return a
    return check


Image = _array_type(_image, _nested(2, _NUM))
Box = _array_type(_box, {"type": "array", "items": _NUM, "minItems": 6, "maxItems": 6})
Matrix33 = _array_type(_fixed((3, 3)), _nested(2, _NUM))
Matrix44 = _array_type(_fixed((4, 4)), _nested(2, _NUM))


def _target(v: Any, info: ValidationInfo) -> int | np.ndarray | None:
    if v is None:
        return None
    if isinstance(v, bool):
        raise ValueError("target: expected an instance id (integer) or a world point [x, y, z]")
    if isinstance(v, (int, np.integer)):
        return int(v)
    a = _as_float_array(v, "target")
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"target: expected an instance id (integer) or a finite world point [x, y, z], got shape {a.shape}")
    return a


Target = Annotated[int | np.ndarray | None, PlainValidator(_target),
                   PlainSerializer(lambda v: v.tolist() if isinstance(v, np.ndarray) else v, when_used="json"),
                   WithJsonSchema({"anyOf": [{"type": "integer"},
                                             {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3},
                                             {"type": "null"}]})]


class AdmissibilityPublic(BaseModel):
    """Scene tests a planned grasp must pass (planners/admissibility.py); all on by default.
    `table: false, free_space: false` is the paper's unconstrained planner."""

    model_config = ConfigDict(extra="forbid")

    table: bool = Field(True, description="fingers and palm, at the grasp and along the pre-grasp approach, at "
                        "least `clearance_m` above the support plane")
    free_space: bool = Field(True, description="at most `max_hand_points` observed points inside the fingers or "
                             "palm swept along the approach, at least `min_closing_points` between the fingers, "
                             "and (labelled clouds) those of one instance only")
    clearance_m: float = Field(0.005, ge=0, le=0.1, description="metres between the hand and the support plane")
    max_hand_points: int = Field(2, ge=0, le=10_000, description="observed points tolerated inside the hand "
                                 "(sensor speckle)")
    min_closing_points: int = Field(5, ge=0, le=10_000, description="observed points needed between the open "
                                    "fingers, at least `min_depth_m` behind the fingertips")
    min_depth_m: float = Field(0.01, ge=0, le=0.05, description="how deep (m) the object must reach into the pads")
    pre_grasp_m: float = Field(0.05, ge=0, le=0.5, description="straight approach swept behind the grasp "
                               "(the cell's pre-grasp distance)")
    finger_margin_m: float = Field(0.004, ge=0, le=0.01, description="metres the fingers are grown by on every "
                                   "side but the back for the hand-points test (a grazing finger stops the approach too)")
    unseen: bool = Field(True, description="the fingers at the grasp lie in space the camera saw: at most "
                         "`max_unseen_fraction` of either finger behind an observed surface as seen from the "
                         "observation's `viewpoint` (no viewpoint: the test is skipped)")
    max_unseen_fraction: float = Field(0.0, ge=0, le=1, description="share of a finger's volume tolerated "
                                       "behind observed surfaces")
    unseen_approach: bool = Field(False, description="apply `unseen` to the fingers swept along the straight "
                                  "approach from `pre_grasp_m` back, not at the grasp only")
    unseen_dilation_px: int = Field(0, ge=0, le=5, description="for `unseen`, every observed surface grown "
                                    "sideways by this many range-image pixels (about one 3 mm voxel each) first")

    def params(self):
        from planners.admissibility import AdmissibilityParams

        return AdmissibilityParams(table=self.table, free_space=self.free_space, clearance=self.clearance_m,
                                   max_hand_points=self.max_hand_points, min_closing_points=self.min_closing_points,
                                   min_depth=self.min_depth_m, pre_grasp=self.pre_grasp_m,
                                   finger_margin=self.finger_margin_m, unseen=self.unseen,
                                   max_unseen_fraction=self.max_unseen_fraction, unseen_approach=self.unseen_approach,
                                   unseen_dilation_px=self.unseen_dilation_px)


class _Schema(BaseModel):
    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)


def _check_up(up: tuple[float, float, float]) -> np.ndarray:
    u = np.asarray(up, dtype=np.float64)
    n = float(np.linalg.norm(u))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError("up: must be a finite non-zero 3-vector")
    return u / n


def _rt_from(poses, positions, quaternions, names: tuple[str, str, str]) -> tuple[np.ndarray, np.ndarray] | None:
    """Either (M,4,4) ``poses`` or ``positions`` + ``quaternions``; None when neither is given."""
    p, pos, quat = names
    if poses is not None:
        if positions is not None or quaternions is not None:
            raise ValueError(f"{p}: give either {p} or {pos} + {quat}, not both")
        return poses_to_rt(poses, p)
    if positions is None and quaternions is None:
        return None
    if positions is None or quaternions is None:
        missing = pos if positions is None else quat
        raise ValueError(f"{missing}: required together with {quat if missing == pos else pos}")
    if len(positions) != len(quaternions):
        raise ValueError(f"{quat}: {len(quaternions)} rows, but {pos} has {len(positions)}")
    return quat_to_matrix(quaternions, quat).astype(np.float32), check_translations(positions, pos)


_FRAME_FIELDS = ("depth_scale", "intrinsics", "camera_pose", "mask", "max_range")


class ObservationFields(_Schema):
    """Fields that describe one observation to crop and encode: a world-frame cloud (``points``,
    ``labels``) or a depth frame (``depth``, ``intrinsics``, ``camera_pose``, ``mask``), which is
    back-projected into one (``service/depth.py``) before anything else sees it."""

    points: Points | None = Field(None, description="(N, 3) float32 points in metres, world frame; "
                                                    "N <= max_points (GET /info)")
    depth: Image | None = Field(None, description="(H, W) depth image instead of points: metres along the optical "
                                "axis (float), or sensor units (uint16, msgpack dtype '<u2') times `depth_scale`; "
                                "0 / NaN = no return")
    depth_scale: float | None = Field(None, gt=0, le=1.0, description="metres per depth unit (e.g. 0.001 for "
                                      "millimetre uint16 frames); required with integer depth")
    intrinsics: Matrix33 | None = Field(None, description="(3, 3) pinhole K in pixels, OpenCV convention: pixel "
                                        "(u, v) = (column, row) at image coordinates (u, v)")
    camera_pose: Matrix44 | None = Field(None, description="(4, 4) T_world_camera (camera -> world), OpenCV optical "
                                         "frame: x right, y down, z forward")
    mask: Image | None = Field(None, description="(H, W) integer instance id per pixel, 0 = background (-> label "
                               "-1); crops are centred on the instances, as with labels")
    max_range: float | None = Field(None, gt=0, le=100.0, description="metres; depth beyond it is dropped "
                                    "(default: keep every finite depth > 0)")
    workspace: Box | None = Field(None, description="[x_lo, y_lo, z_lo, x_hi, y_hi, z_hi] world-frame box; points "
                                  "outside are dropped (depth frames and clouds alike)")
    labels: Labels | None = Field(None, description="(N,) integer instance id per point (crops centred on instances); "
                                                    "optional")
    centers: Centers | None = Field(None, description="(K, 3) explicit crop centres in metres; K <= max_crops; optional")
    up: Vec3 = Field((0.0, 0.0, 1.0), description="world up vector (approach constraint, top-down seeds)")
    crop_radius: float | None = Field(None, gt=0, le=1.0, description="crop radius r_c in metres; must equal "
                                      "the model's r_c (GET /info), which is what the network was trained on")
    max_crops: int | None = Field(None, ge=1, le=1024, description="most crops chosen from clusters/labels; "
                                  "default min(16, the server's max_crops)")
    plane: Plane | None = Field(None, description="support plane [nx, ny, nz, d] in the world frame: n . p = d on "
                                "the surface, n pointing into the free half-space (towards the hand). Wins over "
                                "the plane fitted to the cloud; without either, the plane perpendicular to up "
                                "through the lowest observed point is used (plan responses say which: "
                                "plane_source). `up` still sets the approach-angle limit")
    viewpoint: Viewpoint | None = Field(None, description="where the camera was, [x, y, z] m, world frame: the planner "
                                   "then keeps the fingers out of space the camera could not see (admissibility "
                                   "`unseen`). Depth frames: the camera_pose's position, unless given")

    _observation: dict[str, Any] | None = PrivateAttr(None)

    @property
    def observation_summary(self) -> dict[str, Any] | None:
        """How the cloud was made, when it came from a depth frame or was clipped (responses carry it)."""
        return self._observation

    @model_validator(mode="after")
    def _check_observation(self, info: ValidationInfo) -> "ObservationFields":
        u = _check_up(self.up)
        if self.depth is not None:
            self._from_depth(info)
        else:
            for name in _FRAME_FIELDS:
                if getattr(self, name) is not None:
                    raise ValueError(f"{name}: belongs to a depth frame; send depth + intrinsics + camera_pose")
        if self.plane is not None and float(self.plane[:3] @ u) <= 0.1:
            raise ValueError(f"plane: its normal {np.round(self.plane[:3], 4).tolist()} must point into the free "
                             f"half-space, the side `up` {list(self.up)} points to (n . up > 0.1)")
        if self.points is not None and self.labels is not None and len(self.labels) != len(self.points):
            raise ValueError(f"labels: {len(self.labels)} labels for {len(self.points)} points")
        if self.depth is None and self.workspace is not None and self.points is not None:
            from planners.camera import in_box

            n_in = len(self.points)
            keep = in_box(self.points, self.workspace)
            if not keep.any():
                raise ValueError(f"workspace: none of the {n_in} points lies inside the box")
            self.points = self.points[keep]
            self.labels = None if self.labels is None else self.labels[keep]
            self._observation = {"source": "points", "points_sent": n_in, "points": int(keep.sum())}
        limit = _limit(info, "max_crops", 32)
        if self.max_crops is not None and self.max_crops > limit:
            raise ValueError(f"max_crops: {self.max_crops} exceeds the limit of {limit}")
        return self

    def _from_depth(self, info: ValidationInfo) -> None:
        from service.depth import frame_to_cloud

        if self.points is not None:
            raise ValueError("depth: give either points or a depth frame, not both")
        if self.labels is not None:
            raise ValueError("labels: with a depth frame, send instance ids as `mask` (H x W, 0 = background)")
        for name in ("intrinsics", "camera_pose"):
            if getattr(self, name) is None:
                raise ValueError(f"{name}: required with depth")
        cloud = frame_to_cloud(self.depth, self.intrinsics, self.camera_pose, mask=self.mask,
                               depth_scale=self.depth_scale, workspace=self.workspace, max_range=self.max_range)
        limit = _limit(info, "max_points", 200_000)
        if len(cloud.points) > limit:
            raise ValueError(f"depth: {len(cloud.points)} valid pixels exceed the limit of {limit} points; send a "
                             f"workspace box, a max_range or a smaller frame")
        self.points, self.labels = cloud.points, cloud.labels
        if self.viewpoint is None:
            self.viewpoint = np.asarray(self.camera_pose, np.float64)[:3, 3].copy()
        self._observation = cloud.summary()


class EncodeRequest(ObservationFields):
    """``POST /encode``: crop an observation (a cloud or a depth frame), encode every crop once,
    keep the features in a session."""

    @model_validator(mode="after")
    def _needs_observation(self) -> "EncodeRequest":
        if self.points is None and self.depth is None:
            raise ValueError("points: give points (N, 3) or a depth frame (depth + intrinsics + camera_pose)")
        return self


class Timings(BaseModel):
    """Wall-clock milliseconds per stage plus the micro-batch this request rode in."""

    model_config = ConfigDict(extra="allow")

    total_ms: float = 0.0
    queue_wait_ms: float = 0.0
    compute_ms: float = 0.0


class CropPublic(_Schema):
    index: int = Field(..., description="crop index used by `crop` in /score and /plan")
    center: tuple[float, float, float] = Field(..., description="crop centre in metres, world frame")
    n_points: int = Field(..., description="raw points within r_c of the centre (before resampling to n_points)")


class EncodeResponse(_Schema):
    session_id: str
    crops: list[CropPublic]
    crop_source: str = Field(..., description="how centres were chosen: labels | explicit | clusters")
    expires_in_s: float = Field(..., description="idle seconds left before the session expires")
    weights_id: str
    observation: dict[str, Any] | None = Field(None, description="depth frames: pixels, valid_pixels and points "
                                               "kept (after max_range and workspace); clipped clouds: points kept")
    timings: Timings


class SessionPublic(_Schema):
    session_id: str
    crops: list[CropPublic]
    crop_source: str
    up: tuple[float, float, float]
    bytes: int = Field(..., description="memory held by the cached crops and the observed scene")
    plane: list[float] | None = Field(None, description="support plane [nx, ny, nz, d] used by the planners")
    plane_source: str = Field("none", description="given | fitted | lowest_point | none")
    scene_points: int = Field(0, description="points kept of the observation (voxel-downsampled)")
    age_s: float
    idle_s: float
    expires_in_s: float
    weights_id: str


class ScoreRequest(_Schema):
    """``POST /score``: score poses against a session's cached crops."""

    session_id: str = Field(..., min_length=1, max_length=128)
    poses: Poses | None = Field(None, description="(M, 4, 4) grasp poses T_world_grasp, row-major, metres; "
                                                  "M <= max_poses")
    positions: Positions | None = Field(None, description="(M, 3) tool-centre positions in metres (with quaternions)")
    quaternions: Quaternions | None = Field(None, description="(M, 4) orientations, (x, y, z, w); normalised, "
                                                              "zero norm rejected")
    crop: CropSel = Field(None, description="crop index for all poses, or (M,) one per pose; "
                                                           "default: the crop with the nearest centre")
    admissibility: AdmissibilityPublic | None = Field(None, description="when given, the response also says which "
                                                      "poses pass these scene tests (scores are the model's either way)")
    _R: np.ndarray = PrivateAttr()
    _t: np.ndarray = PrivateAttr()

    @model_validator(mode="after")
    def _to_rt(self) -> "ScoreRequest":
        rt = _rt_from(self.poses, self.positions, self.quaternions, ("poses", "positions", "quaternions"))
        if rt is None:
            raise ValueError("poses: give poses (M, 4, 4) or positions (M, 3) + quaternions (M, 4)")
        self._R, self._t = rt
        if isinstance(self.crop, np.ndarray) and len(self.crop) != len(self._R):
            raise ValueError(f"crop: {len(self.crop)} indices for {len(self._R)} poses")
        return self

    @property
    def rotations(self) -> np.ndarray:
        return self._R

    @property
    def translations(self) -> np.ndarray:
        return self._t


class ScoreResponse(_Schema):
    session_id: str
    quality: FloatArray = Field(..., description="(M,) robustness q in [0, 1], request order")
    collision: FloatArray = Field(..., description="(M,) collision probability c in [0, 1]")
    score: FloatArray = Field(..., description="(M,) ranking score q * (1 - c)")
    admissible: list[bool] | None = Field(None, description="(M,) passes the requested scene tests (only when "
                                          "`admissibility` was sent)")
    rejected_by: list[str | None] | None = Field(None, description="(M,) first failed test: table | "
                                                 "collision_points | empty | two_objects, or null")
    timings: Timings


class CEMParamsPublic(_Schema):
    """CEM over a 9-D pose (paper defaults; at most iterations x samples evaluations per crop)."""

    iterations: int = Field(10, ge=0, le=100)
    samples: int = Field(128, ge=2, le=4096)
    elite_frac: float = Field(0.25, gt=0, le=1)
    seeds_per_crop: int = Field(256, ge=1, le=4096)
    seed_noise_deg: float = Field(15.0, ge=0, le=90)
    stop_patience: int = Field(0, ge=0, le=100, description="early stop per crop (not in the paper): the crop "
                               "stops after this many rounds in a row in which its best score rose by no more "
                               "than stop_min_gain; 0: the paper's fixed budget")
    stop_min_gain: float = Field(0.0, ge=0, lt=1)
    reselect_top: int = Field(0, ge=0, le=256, description="robust final pick (not in the paper; 0: off): the "
                              "best reselect_top candidates per crop are ranked by their mean score over "
                              "reselect_samples copies perturbed with the label protocol's pose noise")
    reselect_samples: int = Field(8, ge=1, le=64)
    reselect_sigma_m: float = Field(0.0025, ge=0, le=0.05)
    reselect_sigma_deg: float = Field(1.0, ge=0, le=30)


class PlanRequest(ObservationFields):
    """``POST /plan``: best grasps by CEM, or by ranking given candidates. Either a ``session_id`` or
    an inline observation (``points`` ...), which is encoded first and kept as a new session."""

    session_id: str | None = Field(None, min_length=1, max_length=128)
    method: Literal["cem", "rank"] = "cem"
    cem: CEMParamsPublic = Field(default_factory=CEMParamsPublic)
    candidates: Poses | None = Field(None, description="rank: (M, 4, 4) candidate poses T_world_grasp; M <= "
                                     "max_poses; none = rank cem.seeds_per_crop antipodal seeds per crop")
    candidate_positions: Positions | None = Field(None, description="rank: (M, 3) positions in metres")
    candidate_quaternions: Quaternions | None = Field(None, description="rank: (M, 4) xyzw orientations")
    crop: CropSel = Field(None, description="rank: crop for all or each candidate; default nearest")
    max_approach_deg: float = Field(45.0, ge=0, le=180, description="angle limit between approach axis and -up")
    admissibility: AdmissibilityPublic = Field(default_factory=AdmissibilityPublic, description="scene tests "
                                               "applied inside CEM (failing samples get quality 0), to ranked "
                                               "candidates and to the final pick")
    sampler: Literal["image_antipodal", "normal_pairs"] = Field("image_antipodal", description="seed sampler: "
                                                                 "`image_antipodal` (top view of each object, "
                                                                 "Dex-Net 2.0 style) or `normal_pairs` (3-D normal "
                                                                 "pairs on the crop points, the earlier sampler)")
    top_k: int | None = Field(None, ge=1, le=20_000, description="grasps returned; default 5 (cem), all (rank)")
    target: Target = Field(None, description="plan on one object only: an instance id (a `labels` / `mask` value) "
                           "or a world point [x, y, z] (the object nearest it); its crop alone is planned on")
    seed: int | None = Field(0, ge=0, description="planner seed (same seed + session -> same grasps); null = random")
    _R: np.ndarray | None = PrivateAttr(None)
    _t: np.ndarray | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _check_plan(self) -> "PlanRequest":
        inline = self.points is not None or self.depth is not None
        if (self.session_id is None) == (not inline):
            raise ValueError("session_id: give either session_id or an inline observation (points or depth), "
                             "exactly one")
        if self.session_id is not None and (self.labels is not None or self.centers is not None):
            raise ValueError("labels: labels/centers describe an inline observation; not allowed with session_id")
        if self.session_id is not None and self.workspace is not None:
            raise ValueError("workspace: clips an inline observation; not allowed with session_id")
        if self.session_id is not None and self.plane is not None:
            raise ValueError("plane: the support plane belongs to an observation (sent with /encode or inline "
                             "points); a session keeps the one it was encoded with")
        rt = _rt_from(self.candidates, self.candidate_positions, self.candidate_quaternions,
                      ("candidates", "candidate_positions", "candidate_quaternions"))
        if self.method == "rank":
            if rt is None:
                if self.crop is not None:
                    raise ValueError("crop: only meaningful with given candidates (seeds are drawn per crop)")
            else:
                self._R, self._t = rt
                if isinstance(self.crop, np.ndarray) and len(self.crop) != len(self._R):
                    raise ValueError(f"crop: {len(self.crop)} indices for {len(self._R)} candidates")
        elif rt is not None or self.crop is not None:
            raise ValueError("candidates: candidates/crop are for method 'rank'; CEM samples its own")
        return self

    @property
    def candidate_rotations(self) -> np.ndarray | None:
        """(M, 3, 3) validated candidate rotations (rank), None when the seed sampler is to be used."""
        return self._R

    @property
    def candidate_translations(self) -> np.ndarray | None:
        return self._t


class GraspPublic(_Schema):
    matrix: Matrix = Field(..., description="(4, 4) T_world_grasp, row-major, metres")
    position: Vector = Field(..., description="(3,) tool-centre point in metres")
    quaternion: Vector = Field(..., description="(4,) orientation (x, y, z, w)")
    quality: float
    collision: float
    score: float = Field(..., description="q * (1 - c)")
    crop: int
    width: float | None = Field(None, description="estimated jaw opening in metres (null: no crop point between "
                                                  "the fingers)")
    index: int | None = Field(None, description="rank: the candidate's row in the request")
    pre_grasp: Matrix = Field(..., description="(4, 4) T_world_pregrasp: the grasp moved pre_grasp_distance_m "
                              "(GET /info gripper) back along its approach axis (-z): where the straight approach "
                              "the admissibility tests swept starts")


class PlanResponse(_Schema):
    session_id: str
    crops: list[CropPublic] = Field(..., description="the session's crops (an inline observation made a new session)")
    crop_source: str
    expires_in_s: float
    weights_id: str
    method: str
    target_crop: int | None = Field(None, description="the crop `target` selected (planning was restricted to it)")
    observation: dict[str, Any] | None = Field(None, description="inline depth frame: pixels, valid_pixels, points")
    grasps: list[GraspPublic] = Field(..., description="best first")
    evaluations: int = Field(..., description="candidates the network scored (inadmissible ones are not)")
    candidates: int = Field(..., description="candidates generated or given")
    reason: str | None = Field(None, description="why fewer grasps than asked (e.g. all over the tilt limit)")
    dropped: dict[str, int] = Field(default_factory=dict, description="candidates that failed a test, by the first "
                                    "one failed: tilt | outside_crop | table | collision_points | empty | two_objects")
    seeds: dict[str, Any] = Field(default_factory=dict, description="seed sampler used, antipodal pairs and "
                                  "admissible seeds per crop")
    plane: list[float] | None = Field(None, description="support plane [nx, ny, nz, d] the tests used")
    plane_source: str = Field("none", description="given | fitted | lowest_point | none")
    timings: Timings


class ViewTokenResponse(_Schema):
    token: str = Field(..., description="opens GET /sessions/{id}/view?token=... for this session only")
    path: str = Field(..., description="the viewer's URL path, token included")
    expires_in_s: float


class HealthResponse(_Schema):
    status: Literal["ok"] = "ok"


class PrecisionInfo(_Schema):
    """How the worker's scoring precision was chosen at start-up (``EQUIGQ_PRECISION``; service/precision.py)."""

    setting: Literal["auto", "fp32", "bf16"]
    precision: Literal["fp32", "bf16"] = Field(..., description="what /score and /plan run in (encoding is always fp32)")
    reason: str
    native_bf16: bool | None = Field(None, description="the CPU does bf16 in hardware; null: not probed (forced)")
    probe: str = Field(..., description="how native bf16 support was found out")
    fp32_ms: float | None = Field(None, description="auto: median time of the probe batch in fp32 on the worker")
    bf16_ms: float | None = None
    speedup: float | None = Field(None, description="fp32_ms / bf16_ms")
    probe_poses: int | None = None
    agreement_checked: bool = Field(..., description="max |fp32 - bf16| below was measured on the fixed seeded "
                                                     "probe batch (auto and bf16)")
    max_abs_dq: float | None = None
    max_abs_dc: float | None = None
    max_abs_dscore: float | None = None
    validation_checked: bool = Field(False, description="validation metrics and cell GSR compared at this precision: "
                                                        "never at start-up (done offline)")
    min_speedup: float
    max_abs_delta: float


class ReadyResponse(_Schema):
    ready: bool
    detail: str
    random_init: bool | None = None
    precision: PrecisionInfo | None = Field(None, description="when ready: the scoring precision and why")
    code: str | None = Field(None, description="why not ready: not_ready (loading, draining) or store_unavailable "
                                               "(the shared session store does not answer)")
    store: str | None = Field(None, description="where sessions live: 'memory' (this process) or the Redis URL, "
                                                "password masked")


class InfoResponse(_Schema):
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
    precision: PrecisionInfo | None = None


class ErrorResponse(_Schema):
    code: str = Field(..., description="machine-readable: invalid_input, no_crops, session_not_found, overloaded, "
                                       "not_ready, payload_too_large, unauthorized, not_found, internal_error")
    detail: str
    field: str | None = Field(None, description="the request field at fault, when one is")
