"""Operations: ``/health`` (live), ``/ready`` (loaded + warmed up), ``/info``, ``/metrics``.
Health and readiness stay open when auth is on: orchestrators probe them without keys."""
from __future__ import annotations

import asyncio
from importlib import metadata

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse

from clients import wire
from planners import hand
from service.deps import ApiKey, EvaluatorDep, MetricsDep, SettingsDep, StoreDep, WorkerDep
from service.errors import StoreUnavailable
from service.routers._responses import errors
from service.schemas import HealthResponse, InfoResponse, PrecisionInfo, ReadyResponse

router = APIRouter(tags=["operations"])

#: CONVENTIONS.md, "The gripper".
GRIPPER = {
    "type": "parallel_jaw",
    "max_opening_m": hand.MAX_OPENING,
    "finger_depth_m": hand.FINGER_DEPTH,
    "pre_grasp_distance_m": hand.PRE_GRASP_DISTANCE,
    # what a motion planner needs to turn T_world_grasp into arm targets without reading our docs
    "tcp_to_flange_m": round(hand.TCP_OFFSET, 5),
    "finger_length_m": hand.FINGER_LENGTH,
    "finger_width_m": hand.FINGER_WIDTH,
    "finger_thickness_m": hand.FINGER_THICKNESS,
    # the panda_hand link (hand.obj's frame, where the hand mounts on the arm) in the grasp frame, as
    # sim/gripper.py places it; a real Panda adds its own flange -> panda_hand yaw (-45 deg)
    "T_grasp_hand_link": [[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, round(-hand.TCP_OFFSET, 5)],
                       [0.0, 0.0, 0.0, 1.0]],
    "pre_grasp": "T_world_pregrasp = T_world_grasp @ Trans(0, 0, -pre_grasp_m): the straight approach along +z "
                 "ends at the grasp; /plan returns it per grasp (pre_grasp_m = admissibility.pre_grasp_m, "
                 "default pre_grasp_distance_m)",
    "boxes": hand.describe(),
    "model": "Franka Panda hand",
    "frame": "T_world_grasp: x = closing axis, z = approach (hand -> object), y = z x x; t = TCP between fingertips",
    "quaternion_order": "xyzw",
}
RANDOM_INIT_WARNING = "random-init model: scores are meaningless until trained weights are served"


def _precision(request: Request) -> PrecisionInfo | None:
    decision = request.app.state.precision.decision
    return None if decision is None else PrecisionInfo(**decision.public())


def _version() -> str:
    try:
        return metadata.version("equigq")
    except metadata.PackageNotFoundError:
        return "0+unknown"


@router.get("/health", operation_id="health", response_model=HealthResponse)
async def health() -> HealthResponse:
    """Liveness: the process answers. Says nothing about the model (see /ready)."""
    return HealthResponse()


@router.get("/ready", operation_id="ready", response_model=ReadyResponse, responses={503: {"model": ReadyResponse}})
async def ready(request: Request, worker: WorkerDep, store: StoreDep) -> JSONResponse:
    """Readiness: weights loaded and warmed up, not draining, and the session store answers; 503 otherwise."""
    ping = getattr(store, "ping", None)  # only a store in another process has something to probe
    where = store.where()
    ev = worker.evaluator
    if not worker.ready or ev is None:
        detail = "draining" if ev is not None else "loading model"
        return JSONResponse(ReadyResponse(ready=False, detail=detail, code="not_ready", store=where).model_dump(),
                            status_code=503)
    if ping is not None:
        try:  # in a thread: a stuck Redis must not hold the event loop for the probe's sake
            await asyncio.to_thread(ping)
        except StoreUnavailable as e:
            # out of rotation: every session call would answer 503 until the store is back
            return JSONResponse(ReadyResponse(ready=False, detail=e.detail, code=e.code, store=where).model_dump(),
                                status_code=503, headers=e.headers)
    detail = f"serving {ev.name} weights {ev.weights_id}"
    if ev.is_random_init:
        detail += f" -- {RANDOM_INIT_WARNING}"
    return JSONResponse(ReadyResponse(ready=True, detail=detail, random_init=ev.is_random_init,
                                      store=where, precision=_precision(request)).model_dump())


@router.get("/info", operation_id="info", response_model=InfoResponse, dependencies=[ApiKey], responses=errors(401, 503))
async def info(request: Request, ev: EvaluatorDep, settings: SettingsDep) -> InfoResponse:
    """Model name, version, weights, configuration, gripper, limits and transports."""
    return InfoResponse(
        name=ev.name, version=_version(), weights_id=ev.weights_id, random_init=ev.is_random_init,
        warning=RANDOM_INIT_WARNING if ev.is_random_init else None, config=ev.config.to_dict(),
        crop_radius=ev.crop_radius, n_points=ev.n_points, gripper=GRIPPER,
        limits={
            "max_points": settings.max_points, "max_poses": settings.max_poses, "max_crops": settings.max_crops,
            "max_body_bytes": settings.max_body_bytes, "max_cem_evaluations": settings.max_cem_evaluations,
            "session_ttl_s": settings.session_ttl_s, "session_budget_bytes": settings.session_budget_bytes,
            "queue_size": settings.queue_size, "max_batch_poses": settings.max_batch_poses,
        },
        transports={"json": wire.JSON, "binary": wire.MSGPACK},
        auth=settings.auth_enabled,
        precision=_precision(request),
    )


@router.get("/metrics", operation_id="metrics", dependencies=[ApiKey], responses=errors(401),
            response_class=Response)
async def metrics(m: MetricsDep) -> Response:
    """Prometheus text format: requests, latencies, queue wait, batch sizes, sessions and bytes held."""
    return Response(m.render(), media_type="text/plain; version=0.0.4; charset=utf-8")
