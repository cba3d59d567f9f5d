"""``AsyncGraspClient``: the asyncio SDK (I/O only; everything else is in ``clients/_base.py``)."""
from __future__ import annotations

import asyncio
import time
from typing import Any, Mapping

import httpx

from clients._base import DEFAULT_TIMEOUT, BaseGraspClient, Call
from clients.errors import ConnectionFailed, SessionNotFound, Timeout
from clients.types import Plan, Scores, ServerInfo, Session, SessionInfo

__all__ = ["AsyncGraspClient"]


class AsyncGraspClient(BaseGraspClient):
    """Same API as ``GraspClient`` with ``await``; ``transport=`` takes an ``httpx.AsyncBaseTransport``
    (e.g. ``httpx.ASGITransport(app)``). A re-encode after expiry updates the shared ``Session``
    handle; concurrent calls on one expired handle may each re-encode once (harmless, idempotent)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", *, transport: httpx.AsyncBaseTransport | None = None,
                 timeout: float | httpx.Timeout | None = DEFAULT_TIMEOUT, **kwargs: Any) -> None:
        super().__init__(base_url, timeout=timeout, **kwargs)
        self._http = httpx.AsyncClient(base_url=self.base_url, transport=transport, timeout=self.timeout)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncGraspClient":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    # -- I/O ----------------------------------------------------------------------------------------
    async def _request(self, call: Call) -> Any:
        content = self._content(call.body)
        headers = self._headers(content is not None, call)
        attempt = 0
        first = time.monotonic()
        while True:
            try:
                response = await self._http.request(call.method, call.path, content=content, headers=headers)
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
            await asyncio.sleep(delay)
            attempt += 1

    async def _with_session(self, session: Session | str, make: Any) -> Any:
        try:
            return await self._request(make(self._session_id(session)))
        except SessionNotFound:
            if not self._can_reencode(session):
                raise
            assert isinstance(session, Session)
            session._update(await self._request(self._encode_call(session._observation)))
            session.reencodes += 1
            return await self._request(make(session.session_id))

    # -- API ----------------------------------------------------------------------------------------
    async def encode(self, points: Any, *, labels: Any = None, centers: Any = None, up: Any = None,
                     crop_radius: float | None = None, max_crops: int | None = None, plane: Any = None,
                     viewpoint: Any = None) -> Session:
        return await self._request(self._encode_call(self._observation(points, labels, centers, up, crop_radius,
                                                                       max_crops, plane, viewpoint)))

    async def encode_depth(self, depth: Any, intrinsics: Any, camera_pose: Any, *, mask: Any = None,
                     depth_scale: float | None = None, workspace: Any = None, max_range: float | None = None,
                     centers: Any = None, up: Any = None, crop_radius: float | None = None,
                     max_crops: int | None = None, plane: Any = None) -> Session:
        """Upload a depth frame instead of a cloud: ``depth`` (H, W) metres (float) or sensor units
        (uint16, with ``depth_scale``, e.g. 0.001), ``intrinsics`` K (3, 3), ``camera_pose``
        T_world_camera (4, 4, OpenCV optical frame), ``mask`` (H, W) instance ids (0 = background),
        ``workspace`` [x_lo, y_lo, z_lo, x_hi, y_hi, z_hi] world box; the server back-projects."""
        obs = self._depth_observation(depth, intrinsics, camera_pose, mask, depth_scale, workspace, max_range,
                                      centers, up, crop_radius, max_crops, plane)
        return await self._request(self._encode_call(obs))

    async def plan_depth(self, depth: Any, intrinsics: Any, camera_pose: Any, *, mask: Any = None,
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
        return await self._request(self._plan_call(None, obs, None, opts))

    async def score(self, session: Session | str, poses: Any = None, *, positions: Any = None,
                    quaternions: Any = None, crop: Any = None, admissibility: Mapping[str, Any] | None = None) -> Scores:
        return await self._with_session(session, lambda sid: self._score_call(sid, poses, positions, quaternions, crop,
                                                                                     admissibility))

    async def plan(self, session: Session | str | None = None, *, points: Any = None, labels: Any = None,
                   centers: Any = None, up: Any = None, method: str = "cem", candidates: Any = None,
                   candidate_positions: Any = None, candidate_quaternions: Any = None, crop: Any = None,
                   cem: Mapping[str, Any] | None = None, max_approach_deg: float = 45.0, top_k: int | None = None,
                   seed: int | None = 0, plane: Any = None, admissibility: Mapping[str, Any] | None = None,
                   sampler: str | None = None, target: Any = None, viewpoint: Any = None) -> Plan:
        opts = self._plan_options(method, candidates, candidate_positions, candidate_quaternions, crop, cem,
                                  max_approach_deg, top_k, seed, up if session is not None else None,
                                  admissibility, sampler, target)
        if session is None:
            obs = self._observation(points, labels, centers, up, None, None, plane, viewpoint)
            return await self._request(self._plan_call(None, obs, None, opts))
        return await self._with_session(session, lambda sid: self._plan_call(sid, None, session, dict(opts)))

    async def get_session(self, session: Session | str) -> SessionInfo:
        return await self._request(self._get_session_call(self._session_id(session)))

    async def view_url(self, session: Session | str) -> str:
        """A browser link to the session viewer (cloud, crops, last plan's grasps), carrying a
        short-lived view token instead of the API key (valid ``EQUIGQ_VIEW_TOKEN_TTL_S``, 300 s)."""
        return await self._request(self._view_url_call(self._session_id(session)))

    async def delete_session(self, session: Session | str) -> None:
        await self._request(self._delete_call(self._session_id(session)))

    async def info(self) -> ServerInfo:
        return await self._request(self._info_call())

    async def health(self) -> dict:
        return await self._request(self._health_call("/health"))

    async def ready(self) -> dict:
        return await self._request(self._health_call("/ready"))

    async def metrics(self) -> str:
        return await self._request(self._metrics_call())
