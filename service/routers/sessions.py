"""Sessions: ``POST /encode`` (crop + encode once), ``GET``/``DELETE /sessions/{session_id}``."""
from __future__ import annotations

import time

from fastapi import APIRouter, Request, Response

from service.deps import ApiKey, SettingsDep, StoreDep, WorkerDep
from service.jobs import client_watch, crops_public, encode_observation, idempotency_key, timings
from service.routers._responses import errors
from service.schemas import EncodeRequest, EncodeResponse, SessionPublic
from service.transport import body_openapi, parse_body, respond

router = APIRouter(tags=["sessions"], dependencies=[ApiKey])


@router.post("/encode", operation_id="encode", response_model=EncodeResponse,
             responses=errors(401, 413, 415, 422, 503, 504), openapi_extra=body_openapi(EncodeRequest))
async def encode(request: Request, settings: SettingsDep, store: StoreDep, worker: WorkerDep) -> Response:
    """Choose crop centres (explicit `centers` > instance `labels` > table removal + clustering),
    encode every crop once, and keep the features as a session for /score and /plan. With an
    `Idempotency-Key` header, a repeat of the same key answers with the session already made
    (while it lives), so a retried upload never leaves two sessions."""
    t0 = time.perf_counter()
    req = await parse_body(request, EncodeRequest, settings)
    parse_ms = 1e3 * (time.perf_counter() - t0)
    async with client_watch(request) as token:
        session, stats, phases = await encode_observation(req, store, worker, settings, token,
                                                          key=idempotency_key(request))
    body = EncodeResponse(session_id=session.id, crops=crops_public(session), crop_source=session.crop_source,
                          expires_in_s=store.expires_in(session), weights_id=session.weights_id,
                          observation=req.observation_summary, timings=timings(t0, stats, parse_ms=parse_ms, **phases))
    return await respond(request, body)


@router.get("/sessions/{session_id}", operation_id="get_session", response_model=SessionPublic,
            responses=errors(401, 404))
async def get_session(session_id: str, request: Request, store: StoreDep) -> Response:
    """A session's crops and memory; reading it refreshes its idle TTL."""
    s = store.get(session_id)
    body = SessionPublic(session_id=s.id, crops=crops_public(s), crop_source=s.crop_source,
                         up=tuple(float(x) for x in s.up), bytes=s.nbytes,
                         plane=None if s.scene is None or s.scene.plane is None else [float(v) for v in s.scene.plane],
                         plane_source="none" if s.scene is None else s.scene.plane_source,
                         scene_points=0 if s.scene is None else len(s.scene.points),
                         age_s=store.age(s), idle_s=store.idle(s),
                         expires_in_s=store.expires_in(s), weights_id=s.weights_id)
    return await respond(request, body)


@router.delete("/sessions/{session_id}", operation_id="delete_session", status_code=204,
               responses=errors(401, 404))
async def delete_session(session_id: str, store: StoreDep) -> Response:
    """Free a session's memory now instead of waiting for its TTL."""
    store.delete(session_id)
    return Response(status_code=204)
