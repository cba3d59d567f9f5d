"""Grasps: ``POST /score`` (micro-batched across sessions) and ``POST /plan`` (CEM or ranking)."""
from __future__ import annotations

import asyncio
import time

import numpy as np
from fastapi import APIRouter, Request, Response

from service.deps import ApiKey, SettingsDep, StoreDep, WorkerDep
from service.errors import InvalidInput
from service.jobs import (check_crop, client_watch, crops_public, encode_observation, idempotency_key, plan_on_worker,
                          pre_grasp_pose, score_admissibility, session_for_model, target_crop, timings)
from service.routers._responses import errors
from service.sessions import LastPlan
from service.schemas import GraspPublic, PlanRequest, PlanResponse, ScoreRequest, ScoreResponse
from service.transport import body_openapi, parse_body, respond

router = APIRouter(tags=["grasps"], dependencies=[ApiKey])


@router.post("/score", operation_id="score", response_model=ScoreResponse,
             responses=errors(401, 404, 413, 415, 422, 503), openapi_extra=body_openapi(ScoreRequest))
async def score(request: Request, settings: SettingsDep, store: StoreDep, worker: WorkerDep) -> Response:
    """Quality q, collision c and score q(1-c) for every pose, in request order. Concurrent
    requests (any sessions) are fused into one forward pass on the inference worker."""
    t0 = time.perf_counter()
    req = await parse_body(request, ScoreRequest, settings)
    parse_ms = 1e3 * (time.perf_counter() - t0)
    s = session_for_model(store, req.session_id, worker)
    check_crop(req.crop, s.n_crops)
    async with client_watch(request) as token:
        out, stats = await worker.score(s.encoded, req.rotations, req.translations, req.crop, token=token)
    flags: dict = {}
    if req.admissibility is not None:
        # numpy only, a few ms per thousand poses: not worth a trip through the torch worker
        adm, first = await asyncio.to_thread(score_admissibility, s, req.rotations, req.translations, req.admissibility)
        flags = {"admissible": adm, "rejected_by": first}
    body = ScoreResponse(session_id=s.id, quality=out.quality, collision=out.collision, score=out.score, **flags,
                         timings=timings(t0, stats, parse_ms=parse_ms))
    return await respond(request, body, large=len(out.quality) > 4096)


@router.post("/plan", operation_id="plan", response_model=PlanResponse,
             responses=errors(401, 404, 413, 415, 422, 503, 504), openapi_extra=body_openapi(PlanRequest))
async def plan(request: Request, settings: SettingsDep, store: StoreDep, worker: WorkerDep) -> Response:
    """Best grasps first. `cem`: antipodal seeds refined by CEM on every crop (paper defaults:
    256 seeds + 10 x 128 samples per crop). `rank`: score the given candidates (or antipodal seeds)
    and sort. An inline observation is encoded first and returned as a new session."""
    t0 = time.perf_counter()
    req = await parse_body(request, PlanRequest, settings)
    parse_ms = 1e3 * (time.perf_counter() - t0)
    async with client_watch(request) as token:
        return await _plan(request, req, settings, store, worker, token, t0, parse_ms)


async def _plan(request: Request, req: PlanRequest, settings, store, worker, token, t0: float,
                parse_ms: float) -> Response:
    extra: dict[str, float] = {}
    if req.session_id is not None:
        s = session_for_model(store, req.session_id, worker)
    else:
        s, enc_stats, phases = await encode_observation(req, store, worker, settings, token,
                                                        key=idempotency_key(request))
        extra = {**phases, "encode_queue_wait_ms": enc_stats.queue_wait_ms if enc_stats else 0.0}
    if req.method == "cem":
        n = s.n_crops * (req.cem.seeds_per_crop + req.cem.iterations * req.cem.samples)
        if n > settings.max_cem_evaluations:
            raise InvalidInput(f"cem: {s.n_crops} crop(s) x (seeds_per_crop + iterations x samples) = {n} "
                               f"evaluations exceed the limit of {settings.max_cem_evaluations}", field="cem")
    elif req.candidate_rotations is None and s.n_crops * req.cem.seeds_per_crop > settings.max_poses:
        raise InvalidInput(f"cem: {s.n_crops} crop(s) x seeds_per_crop exceed max_poses ({settings.max_poses})",
                           field="cem")
    check_crop(req.crop, s.n_crops)
    if req.target is not None and req.crop is not None:
        raise InvalidInput("target: selects the crop itself; send target or crop, not both", field="target")
    crop_k = target_crop(s, req.target)
    up = np.asarray(req.up, np.float64) if "up" in req.model_fields_set else s.up
    res, stats = await worker.call(lambda ev: plan_on_worker(ev, s, req, up, crop_k), label=f"plan_{req.method}",
                                   token=token)
    back = req.admissibility.pre_grasp_m
    grasps = [GraspPublic(matrix=g.matrix, position=g.position, quaternion=g.quaternion, quality=g.quality,
                          collision=g.collision, score=g.score, crop=g.crop, width=g.width, index=g.index,
                          pre_grasp=pre_grasp_pose(g.matrix, back))
              for g in res.grasps]
    s.last_plan = LastPlan(method=req.method, target_crop=crop_k,
                           matrices=np.asarray([g.matrix for g in res.grasps], np.float32).reshape(-1, 4, 4),
                           scores=np.asarray([g.score for g in res.grasps], np.float32),
                           crops=np.asarray([g.crop for g in res.grasps], np.int32),
                           widths=np.asarray([np.nan if g.width is None else g.width for g in res.grasps], np.float32))
    store.update(s)  # another replica's viewer must draw this plan too
    planner_ms = {f"planner_{k}_ms": 1e3 * v for k, v in res.timings.items() if k in ("sample", "cem", "score", "total")}
    body = PlanResponse(session_id=s.id, crops=crops_public(s), crop_source=s.crop_source,
                        expires_in_s=store.expires_in(s), weights_id=s.weights_id, method=req.method,
                        target_crop=crop_k, observation=req.observation_summary, grasps=grasps,
                        evaluations=int(res.evaluations),
                        candidates=int(res.candidates), reason=res.reason, dropped=res.dropped,
                        seeds={k: v for k, v in res.info.items() if k in ("sampler", "antipodal_pairs", "admissible_seeds")},
                        plane=None if s.scene is None or s.scene.plane is None else [float(v) for v in s.scene.plane],
                        plane_source="none" if s.scene is None else s.scene.plane_source,
                        timings=timings(t0, stats, parse_ms=parse_ms, **extra, **planner_ms))
    return await respond(request, body)
