"""What the sync and async clients share: building requests, parsing responses, the retry policy.

Only I/O (send, sleep) is written twice, in ``clients/client.py`` and ``clients/async_client.py``.
"""
from __future__ import annotations

import json
import random
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import httpx
import numpy as np

from clients import wire
from clients.errors import ServerError, error_for
from clients.types import CropInfo, Grasp, Plan, Scores, ServerInfo, Session, SessionInfo

__all__ = ["BaseGraspClient", "Call", "DEFAULT_TIMEOUT"]

#: Connecting should be quick; answers may not be (a CEM plan on CPU takes tens of seconds).
DEFAULT_TIMEOUT = httpx.Timeout(300.0, connect=5.0)


@dataclass(frozen=True)
class Call:
    """One HTTP exchange: what to send, what status means success, how to read the answer."""

    method: str
    path: str
    body: dict[str, Any] | None
    parse: Callable[[Any], Any]
    ok: int = 200
    #: sent as Idempotency-Key (calls that create a session): a retry after the server got the
    #: first attempt answers with the same session instead of making a second one
    idempotency_key: str | None = field(default=None)


def _poses(poses: Any, name: str) -> np.ndarray:
    """(M, 4, 4) array-like or a sequence of ``model.pose.Pose`` -> float64 (M, 4, 4)."""
    if isinstance(poses, Sequence) and poses and hasattr(poses[0], "matrix"):
        poses = [p.matrix for p in poses]
    a = np.asarray(poses, dtype=np.float64)
    if a.shape == (4, 4):
        a = a[None]
    return a


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


def _session_from(d: Mapping[str, Any], observation: dict[str, Any] | None) -> Session:
    return Session(session_id=d["session_id"], crops=[CropInfo.from_wire(c) for c in d.get("crops", [])],
                   crop_source=d.get("crop_source", ""), expires_in_s=float(d.get("expires_in_s", 0.0)),
                   weights_id=d.get("weights_id", ""), timings=dict(d.get("timings", {})),
                   observation=dict(d.get("observation") or {}), _observation=observation)


class BaseGraspClient:
    """Request building, response parsing and retry policy; no I/O."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", *, api_key: str | None = None, binary: bool = True,
                 timeout: float | httpx.Timeout | None = DEFAULT_TIMEOUT, max_retries: int = 12,
                 backoff_s: float = 0.25, max_backoff_s: float = 4.0, retry_window_s: float = 20.0,
                 reencode: bool = True) -> None:
        """binary: send and accept ``application/msgpack`` (raw float32 arrays) instead of JSON.
        max_retries, retry_window_s: after a 503 or a connection error, retry with exponential
        back-off (``Retry-After`` when the server sends it, jittered) up to ``max_retries`` times
        and while the retries start within ``retry_window_s`` of the first attempt; the defaults
        ride through a server restart of 10 s and more. Every call is safe to repeat: reads and
        scores are pure, and calls that create a session carry an Idempotency-Key. reencode:
        when a ``Session`` handle meets ``session_not_found``, upload its observation again and
        retry once."""
        if max_retries < 0:
            raise ValueError("max_retries: must be >= 0")
        if retry_window_s < 0:
            raise ValueError("retry_window_s: must be >= 0")
        self.retry_window_s = retry_window_s
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.binary = binary
        self.timeout = timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout)
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.reencode = reencode
        self._rng = random.Random()

    # -- wire -------------------------------------------------------------------------------------
    def _headers(self, has_body: bool, call: Call | None = None) -> dict[str, str]:
        h = {"Accept": wire.MSGPACK if self.binary else wire.JSON}
        if call is not None and call.idempotency_key:
            h["Idempotency-Key"] = call.idempotency_key
        if has_body:
            h["Content-Type"] = wire.MSGPACK if self.binary else wire.JSON
        if self.api_key:
            h["X-API-Key"] = self.api_key
        return h

    def _content(self, body: dict[str, Any] | None) -> bytes | None:
        if body is None:
            return None
        if self.binary:
            return wire.pack(body)
        return json.dumps(_jsonable(body), separators=(",", ":")).encode()

    @staticmethod
    def _payload(response: httpx.Response) -> Any:
        ctype = response.headers.get("content-type", "")
        if wire.is_msgpack(ctype):
            return wire.unpack(response.content)
        if "json" in ctype:
            return response.json()
        return response.text

    def _parse(self, call: Call, response: httpx.Response) -> Any:
        if response.status_code == call.ok:
            return call.parse(self._payload(response) if response.content else None)
        try:
            err = self._payload(response)
        except Exception:
            err = None
        if isinstance(err, dict) and "code" in err:
            cls = error_for(err.get("code"))
            raise cls(str(err.get("detail", "")), field=err.get("field"), status_code=response.status_code,
                      request=response.request, response=response,
                      request_id=response.headers.get("x-request-id"))
        raise ServerError(f"HTTP {response.status_code}: {response.text[:500]}", status_code=response.status_code,
                          request=response.request, response=response)

    def _delay(self, attempt: int, response: httpx.Response | None, elapsed_s: float = 0.0) -> float | None:
        """Seconds to wait before attempt ``attempt + 1``, or None to give up (``elapsed_s``: since
        the first attempt began)."""
        if attempt >= self.max_retries or elapsed_s >= self.retry_window_s:
            return None
        base = min(self.max_backoff_s, self.backoff_s * 2**attempt)
        if response is not None:
            ra = response.headers.get("retry-after")
            try:
                base = min(self.max_backoff_s, max(base, float(ra))) if ra is not None else base
            except ValueError:
                pass
        # Full jitter on the upper half: concurrent clients refused together do not return together.
        delay = base * (0.5 + 0.5 * self._rng.random())
        return max(0.0, min(delay, self.retry_window_s - elapsed_s))

    # -- calls ----------------------------------------------------------------------------------------
    @staticmethod
    def _observation(points: Any, labels: Any, centers: Any, up: Any, crop_radius: float | None,
                     max_crops: int | None, plane: Any = None, viewpoint: Any = None) -> dict[str, Any]:
        """plane: optional support plane [nx, ny, nz, d], n . p = d on it, n towards the hand;
        viewpoint: optional camera position [x, y, z] (world frame), for the ``unseen`` test."""
        return _drop_none({
            "plane": None if plane is None else [float(x) for x in np.asarray(plane, np.float64).reshape(-1)],
            "viewpoint": None if viewpoint is None else [float(x) for x in np.asarray(viewpoint, np.float64).reshape(-1)],
            "points": np.asarray(points, dtype=np.float32),
            "labels": None if labels is None else np.asarray(labels, dtype=np.int64),
            "centers": None if centers is None else np.asarray(centers, dtype=np.float32),
            "up": None if up is None else [float(x) for x in up],
            "crop_radius": crop_radius,
            "max_crops": max_crops,
        })

    @staticmethod
    def _depth_observation(depth: Any, intrinsics: Any, camera_pose: Any, mask: Any, depth_scale: float | None,
                           workspace: Any, max_range: float | None, centers: Any, up: Any,
                           crop_radius: float | None, max_crops: int | None, plane: Any = None) -> dict[str, Any]:
        """A depth frame as the server takes it. uint16 frames travel as they are (``<u2``, with
        ``depth_scale``); float frames as float32 metres. K and the pose go as plain lists, i.e.
        float64 in both forms: rounding them to float32 would move far points by ~0.1 um and could
        change which points fall inside a crop."""
        d = np.asarray(depth)
        if d.dtype != np.uint16:
            d = d.astype(np.float32) if d.dtype.kind == "f" else d
        return _drop_none({
            "depth": d,
            "depth_scale": None if depth_scale is None else float(depth_scale),
            "intrinsics": np.asarray(intrinsics, np.float64).tolist(),
            "camera_pose": np.asarray(camera_pose, np.float64).tolist(),
            "mask": None if mask is None else np.asarray(mask, np.int32),
            "workspace": None if workspace is None else [float(x) for x in np.asarray(workspace, np.float64).ravel()],
            "max_range": None if max_range is None else float(max_range),
            "plane": None if plane is None else [float(x) for x in np.asarray(plane, np.float64).reshape(-1)],
            "centers": None if centers is None else np.asarray(centers, dtype=np.float32),
            "up": None if up is None else [float(x) for x in up],
            "crop_radius": crop_radius,
            "max_crops": max_crops,
        })

    def _encode_call(self, observation: dict[str, Any]) -> Call:
        return Call("POST", "/encode", observation, lambda d: _session_from(d, observation),
                    idempotency_key=uuid.uuid4().hex)

    def _score_call(self, session_id: str, poses: Any, positions: Any, quaternions: Any, crop: Any,
                    admissibility: Mapping[str, Any] | None = None) -> Call:
        body = _drop_none({
            "admissibility": None if admissibility is None else dict(admissibility),
            "session_id": session_id,
            "poses": None if poses is None else _poses(poses, "poses"),
            "positions": None if positions is None else np.asarray(positions, dtype=np.float64),
            "quaternions": None if quaternions is None else np.asarray(quaternions, dtype=np.float64),
            "crop": None if crop is None else (int(crop) if np.ndim(crop) == 0 else np.asarray(crop, np.int64)),
        })

        def parse(d: dict) -> Scores:
            adm = d.get("admissible")
            return Scores(np.asarray(d["quality"], np.float32), np.asarray(d["collision"], np.float32),
                          np.asarray(d["score"], np.float32), dict(d.get("timings", {})), d["session_id"],
                          None if adm is None else np.asarray(adm, bool), d.get("rejected_by"))

        return Call("POST", "/score", body, parse)

    def _plan_call(self, session_id: str | None, observation: dict[str, Any] | None, session: Session | str | None,
                   options: dict[str, Any]) -> Call:
        body: dict[str, Any] = dict(observation or {})
        if session_id is not None:
            body["session_id"] = session_id
        for k in ("candidates", "candidate_positions", "candidate_quaternions"):
            if options.get(k) is not None:
                options[k] = _poses(options[k], k) if k == "candidates" else np.asarray(options[k], np.float64)
        if options.get("crop") is not None and np.ndim(options["crop"]):
            options["crop"] = np.asarray(options["crop"], np.int64)
        body.update(_drop_none(options))

        def parse(d: dict) -> Plan:
            handle: Session | str
            if observation is not None:
                handle = _session_from(d, observation)
            elif isinstance(session, Session):
                handle = session
            else:
                handle = d["session_id"]
            plane = d.get("plane")
            return Plan([Grasp.from_wire(g) for g in d["grasps"]], d["method"], int(d["evaluations"]),
                        int(d.get("candidates", 0)), d.get("reason"), dict(d.get("timings", {})), handle,
                        {k: int(v) for k, v in (d.get("dropped") or {}).items()}, dict(d.get("seeds") or {}),
                        None if plane is None else np.asarray(plane, np.float64), d.get("plane_source", "none"),
                        d.get("target_crop"))

        # an inline observation becomes a session: same protection as /encode
        return Call("POST", "/plan", body, parse, idempotency_key=uuid.uuid4().hex if observation is not None else None)

    @staticmethod
    def _get_session_call(session_id: str) -> Call:
        def parse(d: dict) -> SessionInfo:
            plane = d.get("plane")
            return SessionInfo(d["session_id"], [CropInfo.from_wire(c) for c in d["crops"]], d["crop_source"],
                               np.asarray(d["up"], np.float64), int(d["bytes"]), float(d["age_s"]),
                               float(d["idle_s"]), float(d["expires_in_s"]), d["weights_id"],
                               None if plane is None else np.asarray(plane, np.float64), d.get("plane_source", "none"),
                               int(d.get("scene_points", 0)))

        return Call("GET", f"/sessions/{session_id}", None, parse)

    def _view_url_call(self, session_id: str) -> Call:
        return Call("POST", f"/sessions/{session_id}/view-token", None, lambda d: self.base_url + d["path"])

    @staticmethod
    def _delete_call(session_id: str) -> Call:
        return Call("DELETE", f"/sessions/{session_id}", None, lambda d: None, ok=204)

    @staticmethod
    def _info_call() -> Call:
        optional = {"precision"}
        return Call("GET", "/info", None, lambda d: ServerInfo(**{k: d[k] if k not in optional else d.get(k)
                                                                 for k in ServerInfo.__dataclass_fields__}))

    @staticmethod
    def _health_call(path: str) -> Call:
        return Call("GET", path, None, lambda d: d)

    @staticmethod
    def _metrics_call() -> Call:
        return Call("GET", "/metrics", None, lambda d: d)

    @staticmethod
    def _session_id(session: Session | str) -> str:
        return session.session_id if isinstance(session, Session) else str(session)

    def _can_reencode(self, session: Session | str | None) -> bool:
        return self.reencode and isinstance(session, Session) and session._observation is not None

    @staticmethod
    def _plan_options(method: str, candidates: Any, candidate_positions: Any, candidate_quaternions: Any, crop: Any,
                      cem: Mapping[str, Any] | None, max_approach_deg: float, top_k: int | None, seed: int | None,
                      up: Any, admissibility: Mapping[str, Any] | None = None, sampler: str | None = None,
                      target: Any = None) -> dict[str, Any]:
        if target is not None and not isinstance(target, (int, np.integer)):
            target = [float(x) for x in np.asarray(target, np.float64).ravel()]
        return {"target": None if target is None else (int(target) if isinstance(target, (int, np.integer)) else target),
                "admissibility": None if admissibility is None else dict(admissibility), "sampler": sampler,"method": method, "candidates": candidates, "candidate_positions": candidate_positions,
                "candidate_quaternions": candidate_quaternions, "crop": crop,
                "cem": dict(cem) if cem is not None else None, "max_approach_deg": float(max_approach_deg),
                "top_k": top_k, "seed": seed, "up": None if up is None else [float(x) for x in up]}
