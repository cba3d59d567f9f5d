"""What runs *on* the inference worker (crop finding, encoding, planning) and the async helpers
the routers await. Nothing here touches torch directly; the evaluator does, on the worker thread."""
from __future__ import annotations

import asyncio
import contextlib
import re
import time
from typing import Any, AsyncIterator

import numpy as np
from fastapi import Request

from service.errors import InvalidInput, NoCrops, SessionNotFound
from service.memory import held_bytes
from service.schemas import CropPublic, PlanRequest, Timings, ObservationFields
from service.sessions import Session
from service.stores import Store
from service.settings import Settings
from service.worker import CancelToken, InferenceWorker, JobStats

__all__ = ["encode_observation", "check_crop", "crops_public", "timings", "warmup", "plan_on_worker", "target_crop", "pre_grasp_pose",
           "score_admissibility", "client_watch", "idempotency_key", "session_for_model"]

_IDEM_KEY = re.compile(r"^[A-Za-z0-9._:-]{8,128}$")


@contextlib.asynccontextmanager
async def client_watch(request: Request) -> AsyncIterator[CancelToken]:
    """A token that is set when the client disconnects while its job waits or runs, so that the
    worker skips or stops it. Only after the body has been read: the ASGI server then answers
    ``receive()`` with nothing but ``http.disconnect`` (when the client goes, or once the
    response is complete)."""
    token = CancelToken()

    async def watch() -> None:
        while True:
            msg = await request.receive()
            if msg.get("type") == "http.disconnect":
                token.set()
                return

    task = asyncio.ensure_future(watch())
    try:
        yield token
    finally:
        task.cancel()


def idempotency_key(request: Request) -> str | None:
    """The ``Idempotency-Key`` header, validated (the SDK sends one per logical /encode)."""
    key = request.headers.get("idempotency-key")
    if key is None:
        return None
    if not _IDEM_KEY.match(key):
        raise InvalidInput("Idempotency-Key: 8-128 characters of A-Z a-z 0-9 . _ : -", field="Idempotency-Key")
    return key


def timings(t0: float, stats: JobStats | None, **extra: float) -> Timings:
    """Response timings in ms; ``t0`` is when the handler started (before the body was read)."""
    d: dict[str, Any] = {"total_ms": 1e3 * (time.perf_counter() - t0)}
    if stats is not None:
        d.update(queue_wait_ms=stats.queue_wait_ms, compute_ms=stats.compute_ms)
        if stats.batch_poses:
            d.update(batch_requests=stats.batch_requests, batch_poses=stats.batch_poses)
    d.update({k: float(v) for k, v in extra.items()})
    return Timings(**d)


def crops_public(s: Session) -> list[CropPublic]:
    return [CropPublic(index=i, center=tuple(float(x) for x in c), n_points=int(n))
            for i, (c, n) in enumerate(zip(s.centers, s.n_raw))]


def check_crop(crop: int | np.ndarray | None, n_crops: int, field: str = "crop") -> None:
    """Out-of-range crop indices are the client's mistake (422), never an internal error."""
    if crop is None:
        return
    idx = np.atleast_1d(np.asarray(crop))
    bad = np.flatnonzero((idx < 0) | (idx >= n_crops))
    if bad.size:
        where = f"{field}[{int(bad[0])}]" if np.ndim(crop) else field
        raise InvalidInput(f"{where}: index {int(idx[bad[0]])} out of range for {n_crops} crop(s) "
                           f"(valid: 0..{n_crops - 1})", field=field)


def _encode_on_worker(ev: Any, req: ObservationFields, max_crops: int) -> tuple[Any, Any, Any, int, dict[str, float]]:
    from planners import find_crop_centers, observe_scene

    t0 = time.perf_counter()
    cc = find_crop_centers(req.points, labels=req.labels, centers=req.centers, up=req.up,
                           crop_radius=ev.crop_radius, max_crops=max_crops)
    t1 = time.perf_counter()
    if len(cc) == 0:
        raise NoCrops(f"points: no crop to encode ({cc.reason or 'no points near any centre'})", field="points")
    scene = observe_scene(req.points, req.labels, up=req.up, plane=req.plane, viewpoint=req.viewpoint)
    t2 = time.perf_counter()
    enc = ev.encode(req.points, cc.centers, plane=scene.plane)
    instances = np.asarray(cc.instances, np.int64)
    # reads torch storages: done here so that not even that touches torch on the event loop
    nbytes = held_bytes(enc, scene, instances)
    return cc, scene, enc, instances, nbytes, {
        "crops_ms": 1e3 * (t1 - t0), "scene_ms": 1e3 * (t2 - t1), "encode_ms": 1e3 * (time.perf_counter() - t2)}


def session_for_model(store: Store, session_id: str, worker: InferenceWorker) -> Session:
    """The session, when the weights this replica serves made it. Replicas sharing one Redis may
    serve different checkpoints for a while (a rolling update): another model's encoder features
    would be scored silently wrong here, so such a session is answered as absent (404; the SDK
    encodes again, on this replica's weights)."""
    s = store.get(session_id)
    ev = worker.evaluator
    if ev is not None and s.weights_id != ev.weights_id:
        raise SessionNotFound(f"session_id: session {session_id!r} was encoded with weights {s.weights_id}, this "
                              f"replica serves {ev.weights_id}; encode the observation again", field="session_id")
    return s


async def encode_observation(req: ObservationFields, store: Store, worker: InferenceWorker,
                             settings: Settings, token: CancelToken | None = None,
                             key: str | None = None) -> tuple[Session, JobStats | None, dict[str, float]]:
    """Crop + encode on the worker, store as a new session (may evict least-recently-used ones).

    ``key`` (the client's Idempotency-Key): a retry of an /encode that the server already did
    answers with that live session instead of a second one; a retry arriving while the first is
    still running waits for it: in this process on its future, across replicas on the store's
    lease (``Store.claim``). (An orphan from a retry without a key lives until its TTL.)"""
    if key is not None:
        done = store.by_idempotency_key(key)
        if done is not None:
            return done, None, {}
        running = store.encoding.get(key)
        if running is not None:
            s = await asyncio.shield(running)
            return store.get(s.id), None, {}
        fut = asyncio.get_running_loop().create_future()
        store.encoding[key] = fut
        try:
            async with store.claim(key, wait_s=settings.queue_timeout_s + settings.job_time_budget_s):
                # another replica may have finished this key while we waited for the lease
                done = store.by_idempotency_key(key)
                if done is not None:
                    s, stats, phases = done, None, {}
                else:
                    s, stats, phases = await _encode(req, store, worker, settings, token, key)
        except BaseException as e:
            fut.set_exception(e)
            fut.exception()  # retrieved: no "never retrieved" warning when nobody else waited
            raise
        else:
            fut.set_result(s)
            return s, stats, phases
        finally:
            store.encoding.pop(key, None)
    return await _encode(req, store, worker, settings, token, None)


async def _encode(req: ObservationFields, store: Store, worker: InferenceWorker, settings: Settings,
                  token: CancelToken | None, key: str | None) -> tuple[Session, JobStats, dict[str, float]]:
    ev = worker.evaluator
    if req.crop_radius is not None and abs(req.crop_radius - ev.crop_radius) > 1e-9:
        raise InvalidInput(f"crop_radius: this model was trained on r_c = {ev.crop_radius:g} m; crops of "
                           f"{req.crop_radius:g} m would give wrong scores", field="crop_radius")
    max_crops = req.max_crops or min(16, settings.max_crops)
    (cc, scene, enc, instances, nbytes, phases), stats = await worker.call(
        lambda e: _encode_on_worker(e, req, max_crops), label="encode", token=token)
    up = np.asarray(req.up, dtype=np.float64)
    session = Session(encoded=enc, centers=np.asarray(enc.centers, np.float32), n_raw=np.asarray(enc.n_raw),
                      crop_source=cc.source, up=up / np.linalg.norm(up), weights_id=ev.weights_id,
                      nbytes=nbytes, scene=scene, instances=instances, idempotency_key=key)
    store.add(session)
    return session, stats, phases


def pre_grasp_pose(matrix: np.ndarray, distance: float) -> np.ndarray:
    """T_world_pregrasp: the grasp translated ``distance`` m along its own -z (back along the approach)."""
    T = np.array(matrix, dtype=np.float64)
    T[:3, 3] -= distance * T[:3, 2]
    return T


def target_crop(s: Session, target: int | np.ndarray | None) -> int | None:
    """The crop a plan's ``target`` selects: an instance id -> the crop centred on that instance; a
    world point -> the crop of the labelled object whose nearest observed point is closest (without
    labels: the nearest crop centre, the best a clustered scene can say). 422 naming ``target``."""
    if target is None:
        return None
    inst = np.asarray(s.instances if s.instances is not None else np.full(s.n_crops, -1), np.int64)
    if isinstance(target, int):
        hit = np.flatnonzero(inst == target)
        if hit.size == 0:
            known = sorted(int(i) for i in inst if i >= 0)
            if not known:
                raise InvalidInput(f"target: instance {target} unknown; this session's crops came from "
                                   f"{s.crop_source}, not labels/mask (send a world point instead)", field="target")
            raise InvalidInput(f"target: instance {target} has no crop in this session (crops are on instances "
                               f"{known}; small or background instances get none)", field="target")
        return int(hit[0])
    p = np.asarray(target, np.float64)
    if s.scene is not None and (inst >= 0).any():
        pts, lab = np.asarray(s.scene.points, np.float64), np.asarray(s.scene.labels)
        on = np.isin(lab, inst[inst >= 0])
        if on.any():
            nearest = int(lab[on][np.argmin(((pts[on] - p) ** 2).sum(1))])
            return int(np.flatnonzero(inst == nearest)[0])
    return int(np.argmin(((np.asarray(s.centers, np.float64) - p) ** 2).sum(1)))


def _one_crop(enc: Any, k: int) -> Any:
    """The encoded crops restricted to crop ``k`` (slices the cached features; worker thread only)."""
    import dataclasses

    sl = slice(k, k + 1)
    return dataclasses.replace(enc, centers=enc.centers[sl], points=enc.points[sl], n_raw=enc.n_raw[sl],
                               features=[f[sl] for f in enc.features])


def plan_on_worker(ev: Any, s: Session, req: PlanRequest, up: np.ndarray, crop_k: int | None = None) -> Any:
    """``plan_cem`` or ``rank_candidates`` on a session with the request's parameters (runs on the
    worker); ``crop_k``: plan on that crop only (``target``), grasps keep the session's crop index."""
    import dataclasses

    from planners import CEMParams, plan_cem, rank_candidates

    p = req.cem
    enc, instances = s.encoded, s.instances
    if crop_k is not None:
        enc = _one_crop(enc, crop_k)
        instances = None if instances is None else instances[crop_k:crop_k + 1]
    common = dict(scene=s.scene, up=up, max_approach_deg=req.max_approach_deg, seed=req.seed,
                  admissibility=req.admissibility.params(), sampler=req.sampler, instances=instances,
                  should_stop=getattr(ev, "check", None))
    if req.method == "cem":
        params = CEMParams(**p.model_dump())  # CEMParamsPublic has exactly CEMParams' fields
        res = plan_cem(ev, enc, params=params, top_k=req.top_k or 5, **common)
    else:
        res = rank_candidates(ev, enc, req.candidate_rotations, req.candidate_translations,
                              crop=req.crop if crop_k is None else None,
                              top_k=req.top_k, n_per_crop=p.seeds_per_crop, noise_deg=p.seed_noise_deg, **common)
    if crop_k is not None:
        res.grasps = [dataclasses.replace(g, crop=crop_k) for g in res.grasps]
    return res


def score_admissibility(s: Session, R: np.ndarray, t: np.ndarray, adm: Any) -> tuple[list[bool], list[str | None]]:
    """Per pose: passes the scene tests?, and the first one it fails (``/score`` when asked)."""
    from planners import check_admissibility

    try:
        a = check_admissibility(R, t, s.scene, adm.params())
    finally:
        s.scene.release()
    return [bool(v) for v in a.ok], a.first_failure()


def warmup(ev: Any) -> None:
    """One small encode + score + planner import, so the first client does not pay for lazy
    initialisation (open3d import, torch kernels, allocator growth)."""
    import planners  # noqa: F401  (imports open3d lazily on first use of crops/seeds)
    from model.pose import random_rotations

    rng = np.random.default_rng(0)
    pts = (rng.normal(size=(2048, 3)) * 0.03).astype(np.float32)
    enc = ev.encode(pts, np.zeros((1, 3), np.float32))
    ev.score(enc, random_rotations(4, rng), np.zeros((4, 3), np.float32))
    planners.find_crop_centers(pts, centers=np.zeros((1, 3), np.float32))
