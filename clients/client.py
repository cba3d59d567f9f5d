"""``GraspClient``: the synchronous SDK (I/O only; everything else is in ``clients/_base.py``)."""
from __future__ import annotations

import time
from typing import Any, Mapping

import httpx

from clients._base import DEFAULT_TIMEOUT, BaseGraspClient, Call
from clients.errors import ConnectionFailed, SessionNotFound, Timeout
from clients.types import Plan, Scores, ServerInfo, Session, SessionInfo

__all__ = ["GraspClient"]


class GraspClient(BaseGraspClient):
    """Blocking client. ``transport=`` replaces the network (tests: the app's ASGI/TestClient
    transport)::

        with GraspClient("http://robot-cell-gpu:8000", api_key=...) as c:
            s = c.encode(points)                  # Session handle (keeps the cloud for re-encoding)
            out = c.score(s, poses)               # Scores: quality, collision, score (M,)
            plan = c.plan(s, method="cem")        # Plan: grasps best first
    """

    def __init__(self, base_url: str = "http://127.0.0.1:8000", *, transport: httpx.BaseTransport | None = None,
                 timeout: float | httpx.Timeout | None = DEFAULT_TIMEOUT, **kwargs: Any) -> None:
        super().__init__(base_url, timeout=timeout, **kwargs)
        self._http = httpx.Client(base_url=self.base_url, transport=transport, timeout=self.timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "GraspClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- I/O ----------------------------------------------------------------------------------------
    def _request(self, call: Call) -> Any:
        content = self._content(call.body)
        headers = self._headers(content is not None, call)
        attempt = 0
        first = time.monotonic()
        while True:
            try:
                response = self._http.request(call.method, call.path, content=content, headers=headers)
            except httpx.ConnectTimeout as e:
                delay, err = self._delay(attempt, None, time.monotonic() - first), e
            except httpx.TimeoutException as e:
                raise Timeout(f"no answer from {self.base_url}{call.path} in time ({e})", request=e.request) from e
            except httpx.TransportError as e:
                delay, err = self._delay(attempt, None, time.monotonic() - first), e
            else:
                if response.status_code != 503 or (delay := self._delay(attempt, response,
                                                                        time.monotonic() - first)) is None:
                    return self._parse(call, response)
                err = None
            if delay is None:
                raise ConnectionFailed(f"{call.method} {self.base_url}{call.path}: {err!r} after {attempt + 1} "
                                       f"attempt(s)", request=getattr(err, "request", None)) from err
            time.sleep(delay)
            attempt += 1

    def _with_session(self, session: Session | str, make: Any) -> Any:
        try:
            return self._request(make(self._session_id(session)))
        except SessionNotFound:
            if not self._can_reencode(session):
                raise
            assert isinstance(session, Session)
            session._update(self._request(self._encode_call(session._observation)))
            session.reencodes += 1
            return self._request(make(session.session_id))

    # -- API ----------------------------------------------------------------------------------------
    def encode(self, points: Any, *, labels: Any = None, centers: Any = None, up: Any = None,
               crop_radius: float | None = None, max_crops: int | None = None, plane: Any = None,
               viewpoint: Any = None) -> Session:
        """Upload a cloud ((N, 3) metres, world frame) and encode its crops once. ``plane``: the
        support surface [nx, ny, nz, d] (n . p = d on it, n towards the hand) when the cell knows
        it; else the server fits it (service/README.md)."""
        return self._request(self._encode_call(self._observation(points, labels, centers, up, crop_radius, max_crops,
                                                                plane, viewpoint)))

    def encode_depth(self, depth: Any, intrinsics: Any, camera_pose: Any, *, mask: Any = None,
                     depth_scale: float | None = None, workspace: Any = None, max_range: float | None = None,
                     centers: Any = None, up: Any = None, crop_radius: float | None = None,
                     max_crops: int | None = None, plane: Any = None) -> Session:
        """Upload a depth frame instead of a cloud: ``depth`` (H, W) metres (float) or sensor units
        (uint16, with ``depth_scale``, e.g. 0.001), ``intrinsics`` K (3, 3), ``camera_pose``
        T_world_camera (4, 4, OpenCV optical frame), ``mask`` (H, W) instance ids (0 = background),
        ``workspace`` [x_lo, y_lo, z_lo, x_hi, y_hi, z_hi] world box; the server back-projects."""
        obs = self._depth_observation(depth, intrinsics, camera_pose, mask, depth_scale, workspace, max_range,
                                      centers, up, crop_radius, max_crops, plane)
        return self._request(self._encode_call(obs))

    def plan_depth(self, depth: Any, intrinsics: Any, camera_pose: Any, *, mask: Any = None,
                   depth_scale: float | None = None, workspace: Any = None, max_range: float | None = None,
                   centers: Any = None, up: Any = None, plane: Any = None, method: str = "cem",
                   target: Any = None, cem: Mapping[str, Any] | None = None, max_approach_deg: float = 45.0,
                   top_k: int | None = None, seed: int | None = 0, admissibility: Mapping[str, Any] | None = None,
                   sampler: str | None = None, candidates: Any = None) -> Plan:
        """Depth frame in, grasps out, in one call (``encode_depth`` + ``plan``); ``plan.session`` is
        a handle for further plans on the same frame (e.g. ``target=`` the next object)."""
        obs = self._depth_observation(depth, intrinsics, camera_pose, mask, depth_scale, workspace, max_range,
                                      centers, up, None, None, plane)
        opts = self._plan_options(method, candidates, None, None, None, cem, max_approach_deg, top_k, seed, None,
                                  admissibility, sampler, target)
        return self._request(self._plan_call(None, obs, None, opts))

    def score(self, session: Session | str, poses: Any = None, *, positions: Any = None, quaternions: Any = None,
              crop: Any = None, admissibility: Mapping[str, Any] | None = None) -> Scores:
        """Score (M, 4, 4) ``poses`` (or ``positions`` + xyzw ``quaternions``) against a session.
        With ``admissibility`` (a dict, ``{}`` for the defaults) the answer also has
        ``admissible`` / ``rejected_by`` per pose."""
        return self._with_session(session, lambda sid: self._score_call(sid, poses, positions, quaternions, crop,
                                                                                     admissibility))

    def plan(self, session: Session | str | None = None, *, points: Any = None, labels: Any = None,
             centers: Any = None, up: Any = None, method: str = "cem", candidates: Any = None,
             candidate_positions: Any = None, candidate_quaternions: Any = None, crop: Any = None,
             cem: Mapping[str, Any] | None = None, max_approach_deg: float = 45.0, top_k: int | None = None,
             seed: int | None = 0, plane: Any = None, admissibility: Mapping[str, Any] | None = None,
             sampler: str | None = None, target: Any = None, viewpoint: Any = None) -> Plan:
        """Plan on a session, or on an inline cloud (``points``; the returned ``plan.session`` is a
        handle for further calls). ``admissibility``: scene tests, e.g. ``{"table": False,
        "free_space": False}`` for the paper's planner (defaults: service/README.md); ``sampler``:
        ``image_antipodal`` (default) or ``normal_pairs``. ``plan.dropped`` counts rejected
        candidates by test."""
        opts = self._plan_options(method, candidates, candidate_positions, candidate_quaternions, crop, cem,
                                  max_approach_deg, top_k, seed, up if session is not None else None,
                                  admissibility, sampler, target)
        if session is None:
            obs = self._observation(points, labels, centers, up, None, None, plane, viewpoint)
            return self._request(self._plan_call(None, obs, None, opts))
        return self._with_session(session, lambda sid: self._plan_call(sid, None, session, dict(opts)))

    def get_session(self, session: Session | str) -> SessionInfo:
        return self._request(self._get_session_call(self._session_id(session)))

    def view_url(self, session: Session | str) -> str:
        """A browser link to the session viewer (cloud, crops, last plan's grasps), carrying a
        short-lived view token instead of the API key (valid ``EQUIGQ_VIEW_TOKEN_TTL_S``, 300 s)."""
        return self._request(self._view_url_call(self._session_id(session)))

    def delete_session(self, session: Session | str) -> None:
        self._request(self._delete_call(self._session_id(session)))

    def info(self) -> ServerInfo:
        return self._request(self._info_call())

    def health(self) -> dict:
        return self._request(self._health_call("/health"))

    def ready(self) -> dict:
        return self._request(self._health_call("/ready"))

    def metrics(self) -> str:
        return self._request(self._metrics_call())
