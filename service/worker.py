"""The one inference thread: every torch call of the service happens here.

Requests submit jobs from the event loop and await an ``asyncio.Future``; the thread resolves it
with ``loop.call_soon_threadsafe``. The queue is bounded by a counter (not ``Queue(maxsize)``) so
that the stop sentinel can always be enqueued behind the jobs it must drain.

Micro-batching: when the thread picks a ``/score`` job it also takes every other score job that is
already waiting (optionally waiting ``batch_window_ms`` for more), up to ``max_batch_poses`` poses,
and runs them as one ``GraspEvaluator.score_many`` forward pass. Under load this happens on its
own: jobs pile up while the previous pass runs. Encode and plan jobs run one at a time, in arrival
order relative to each other. A failing fused pass is retried job by job so that one bad request
cannot fail the others it was batched with.

Work bounds (issue 14): a job whose client left (its :class:`CancelToken` is set) or that waited
``queue_timeout_s`` is never started. A running ``call`` job (encode, CEM, rank) gets a
:class:`BoundedEvaluator` instead of the evaluator: every ``encode``/``score`` it makes first checks
the token and the job's time budget (``job_budget_s``), so CEM stops at its next iteration and a
large rank at its next chunk, raising ``ClientDisconnected`` / ``DeadlineExceeded``. Without a
stop, the calls and hence the results are exactly those of the bare evaluator.
"""
from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from service.errors import ClientDisconnected, DeadlineExceeded, EquiGQError, InvalidInput, NotReady, Overloaded

__all__ = ["InferenceWorker", "JobStats", "WorkerObserver", "CancelToken", "BoundedEvaluator"]

log = logging.getLogger("equigq.service")
_STOP = object()


@dataclass(frozen=True)
class JobStats:
    """How a job went through the worker (copied into the response ``timings``)."""

    queue_wait_ms: float
    compute_ms: float
    batch_requests: int = 1
    batch_poses: int = 0


class WorkerObserver(Protocol):
    def observe_job(self, kind: str, stats: JobStats) -> None: ...
    def observe_batch(self, n_requests: int, n_poses: int, seconds: float) -> None: ...


class CancelToken:
    """Set (from the event loop) when the request's client has gone; read by the worker thread."""

    def __init__(self) -> None:
        self._flag = threading.Event()
        self._loop_event = asyncio.Event()

    def set(self) -> None:
        self._flag.set()
        self._loop_event.set()

    @property
    def is_set(self) -> bool:
        return self._flag.is_set()

    async def wait(self) -> None:
        await self._loop_event.wait()


def _native_chunk(ev: Any) -> int | None:
    """Poses per forward pass inside ``GraspEvaluator._run``; splitting a score call at multiples
    of it runs the very same passes (bit-identical scores). None when it cannot be read."""
    try:
        from model import evaluator as me

        if ev.config.shared_encoding:
            net, _ = ev._scoring_net()
            return max(1, me._SHARED_CHUNK_FLOATS // net.floats_per_grasp)
        return me._encode_chunk(ev.config)
    except Exception:  # a different evaluator (tests, a future model): score in one piece
        return None


class BoundedEvaluator:
    """The evaluator as a ``call`` job sees it: ``encode``/``score`` stop the job when its client
    left or its time budget is spent. Large score calls run in pieces of :data:`SCORE_PIECE`
    poses (rounded to the evaluator's own chunk) so that a rank of 12,288 poses can stop too."""

    SCORE_PIECE = 2048

    def __init__(self, ev: Any, token: CancelToken | None, stop_at: float | None, budget_s: float | None) -> None:
        self._ev, self._token, self._stop_at, self._budget_s = ev, token, stop_at, budget_s
        self.checks = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ev, name)

    def check(self) -> None:
        self.checks += 1
        if self._token is not None and self._token.is_set:
            raise ClientDisconnected("the client closed the connection; job stopped")
        if self._stop_at is not None and time.perf_counter() > self._stop_at:
            raise DeadlineExceeded(f"job stopped after its time budget of {self._budget_s:g} s "
                                   f"(EQUIGQ_JOB_TIME_BUDGET_S); ask for fewer crops, samples or candidates")

    def encode(self, *args: Any, **kw: Any) -> Any:
        self.check()
        return self._ev.encode(*args, **kw)

    def score(self, enc: Any, rotations: Any, translations: Any, crop: Any = None) -> Any:
        self.check()
        m = len(rotations)
        native = _native_chunk(self._ev)
        if native is None or m <= self.SCORE_PIECE:
            return self._ev.score(enc, rotations, translations, crop=crop)
        piece = max(1, self.SCORE_PIECE // native) * native
        crops = np.asarray(crop) if crop is not None and np.ndim(crop) else None
        parts = []
        for a in range(0, m, piece):
            if a:
                self.check()
            c = crop if crops is None else crops[a:a + piece]
            parts.append(self._ev.score(enc, rotations[a:a + piece], translations[a:a + piece], crop=c))
        first = parts[0]
        return type(first)(**{k: np.concatenate([getattr(p, k) for p in parts])
                              for k in ("quality", "collision", "score", "logits")})


@dataclass
class _Job:
    kind: str  # "score" | "call"
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future
    fn: Callable[[Any], Any] | None = None  # "call": fn(evaluator) -> result
    args: tuple | None = None  # "score": (encoded, R, t, crop)
    n_poses: int = 0
    label: str = "call"
    token: CancelToken | None = None
    enqueued: float = field(default_factory=time.perf_counter)
    started: bool = False  # set by the worker thread; read by the waiting request


def _as_service_error(e: BaseException) -> BaseException:
    if isinstance(e, EquiGQError):
        return e
    if isinstance(e, ValueError):
        msg = str(e)
        head = msg.split(":", 1)[0] if ":" in msg else ""
        field_name = head.split("[", 1)[0].strip() if head and " " not in head.strip() else None
        return InvalidInput(msg, field=field_name)
    return e


def _resolve(fut: asyncio.Future, value: Any, exc: BaseException | None) -> None:
    if fut.done():  # the request timed out or was cancelled meanwhile
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(value)


class InferenceWorker:
    """Owns the evaluator; ``start`` loads it on the worker thread (torch never leaves it)."""

    def __init__(self, loader: Callable[[], Any], *, queue_size: int, max_batch_poses: int,
                 batch_window_ms: float = 0.0, queue_timeout_s: float = 30.0, retry_after_s: float = 1.0,
                 warmup: Callable[[Any], None] | None = None, torch_threads: int | None = None,
                 observer: WorkerObserver | None = None, job_budget_s: float | None = None,
                 after_job: Callable[[], Any] | None = None) -> None:
        self._loader = loader
        self._warmup = warmup
        self._torch_threads = torch_threads
        self.queue_size = queue_size
        self.max_batch_poses = max_batch_poses
        self.batch_window_s = batch_window_ms / 1000.0
        self.queue_timeout_s = queue_timeout_s
        self.retry_after_s = retry_after_s
        self._observer = observer
        self.job_budget_s = job_budget_s
        self._after_job = after_job  # e.g. Trimmer.maybe_trim: on this thread, between jobs
        self.skipped = 0  # jobs never started: their client left first
        self.stopped = 0  # jobs stopped early: client left or time budget spent
        self._q: queue.Queue = queue.Queue()
        self._deferred: deque = deque()
        self._pending = 0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._loaded = threading.Event()
        self.evaluator: Any = None
        self.load_error: BaseException | None = None
        self.accepting = False
        self.ready = False
        self.busy = False
        self.batches = 0

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="equigq-inference", daemon=True)
        self._thread.start()

    async def wait_loaded(self, timeout: float | None = None) -> None:
        """Await model load + warm-up; re-raises a load failure (fail fast at start-up)."""
        ok = await asyncio.to_thread(self._loaded.wait, timeout)
        if not ok:
            raise TimeoutError("model did not load in time")
        if self.load_error is not None:
            raise self.load_error

    def stop(self, timeout: float | None = 30.0) -> bool:
        """Refuse new jobs, finish the queued ones, join. Returns True when the thread ended."""
        self.accepting = False
        self.ready = False
        if self._thread is None:
            return True
        self._q.put(_STOP)
        self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        """The inference thread runs (started and not ended by a stop or a crash)."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def depth(self) -> int:
        """Jobs submitted and not yet finished (queued + running)."""
        return self._pending

    # -- submission (event loop) -----------------------------------------------------------------
    async def call(self, fn: Callable[[Any], Any], label: str = "call",
                   token: CancelToken | None = None) -> tuple[Any, JobStats]:
        """Run ``fn(evaluator)`` on the worker thread (``evaluator``: a :class:`BoundedEvaluator`)."""
        loop = asyncio.get_running_loop()
        return await self._submit(_Job("call", loop, loop.create_future(), fn=fn, label=label, token=token))

    async def score(self, encoded: Any, rotations: np.ndarray, translations: np.ndarray,
                    crop: Any = None, token: CancelToken | None = None) -> tuple[Any, JobStats]:
        """Score poses; may be fused with other sessions' concurrent requests."""
        loop = asyncio.get_running_loop()
        job = _Job("score", loop, loop.create_future(), args=(encoded, rotations, translations, crop),
                   n_poses=len(rotations), label="score", token=token)
        return await self._submit(job)

    async def _submit(self, job: _Job) -> tuple[Any, JobStats]:
        if not self.accepting:
            raise NotReady("the service is starting up or shutting down; retry", retry_after_s=self.retry_after_s)
        with self._lock:
            if self._pending >= self.queue_size:
                raise Overloaded(f"inference queue full ({self.queue_size} jobs waiting); retry later",
                                 retry_after_s=self.retry_after_s)
            self._pending += 1
        self._q.put(job)
        shielded = asyncio.shield(job.future)
        # its outcome is read through job.future below; retrieve it here so that asyncio does not
        # report an exception "never retrieved"
        shielded.add_done_callback(lambda f: f.cancelled() or f.exception())
        waiters: set[asyncio.Future] = {shielded}
        gone = None
        if job.token is not None:
            gone = asyncio.ensure_future(job.token.wait())
            waiters.add(gone)
        try:
            await asyncio.wait(waiters, timeout=self.queue_timeout_s, return_when=asyncio.FIRST_COMPLETED)
        finally:
            if gone is not None:
                gone.cancel()
        if job.future.done() or job.started:
            # a started job is not an overload: it finishes, or stops at its next check if its
            # client has gone or its budget is spent
            return await job.future
        job.future.cancel()  # the worker skips it (or discards the result if it just began)
        if job.token is not None and job.token.is_set:
            raise ClientDisconnected("the client closed the connection before its job started")
        raise Overloaded(f"waited {self.queue_timeout_s:g} s in the inference queue; retry later",
                         retry_after_s=self.retry_after_s)

    # -- the thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            if self._torch_threads:
                import torch

                torch.set_num_threads(self._torch_threads)
            self.evaluator = self._loader()
            if self._warmup is not None:
                t0 = time.perf_counter()
                self._warmup(self.evaluator)
                log.info("warm-up took %.0f ms", 1e3 * (time.perf_counter() - t0))
        except BaseException as e:  # reported to the lifespan, which fails start-up
            log.exception("model load failed")
            self.load_error = e
            self._loaded.set()
            return
        self.accepting = self.ready = True
        self._loaded.set()
        while True:
            job = self._next(block=True)
            if job is _STOP:
                # Jobs deferred behind the sentinel were submitted before stop(); finish them.
                while self._deferred:
                    j = self._deferred.popleft()
                    if j is not _STOP:
                        self._execute([j])
                break
            batch = [job]
            if job.kind == "score":
                batch += self._gather(job.n_poses)
            self._execute(batch)

    def _next(self, block: bool, timeout: float | None = None) -> Any:
        if self._deferred:
            return self._deferred.popleft()
        if not block:
            return self._q.get_nowait()
        return self._q.get(timeout=timeout)

    def _gather(self, poses: int) -> list[_Job]:
        """More score jobs already waiting (or arriving within the window), up to the pose cap."""
        extra: list[_Job] = []
        keep: deque = deque()
        deadline = time.perf_counter() + self.batch_window_s
        # Score jobs found among the deferred ones join first, preserving arrival order.
        while self._deferred:
            j = self._deferred.popleft()
            if j is not _STOP and j.kind == "score" and poses + j.n_poses <= self.max_batch_poses:
                extra.append(j)
                poses += j.n_poses
            else:
                keep.append(j)
        self._deferred = keep
        while poses < self.max_batch_poses:
            wait = deadline - time.perf_counter()
            try:
                j = self._q.get(timeout=wait) if wait > 0 else self._q.get_nowait()
            except queue.Empty:
                break
            if j is not _STOP and j.kind == "score" and poses + j.n_poses <= self.max_batch_poses:
                extra.append(j)
                poses += j.n_poses
            else:
                self._deferred.append(j)
                if j is _STOP:
                    break
        return extra

    def _execute(self, batch: list[_Job]) -> None:
        gone = [j for j in batch if j.token is not None and j.token.is_set]
        live = [j for j in batch if not j.future.cancelled() and not any(j is g for g in gone)]
        self.skipped += len(gone)
        for j in gone:
            try:
                j.loop.call_soon_threadsafe(_resolve, j.future, None, ClientDisconnected("client left; job skipped"))
            except RuntimeError:
                pass
        with self._lock:
            self._pending -= len(batch) - len(live)
        if not live:
            return
        self.busy = True
        for j in live:
            j.started = True
        start = time.perf_counter()
        try:
            if live[0].kind == "call":
                j0 = live[0]
                stop_at = None if self.job_budget_s is None else start + self.job_budget_s
                bounded = BoundedEvaluator(self.evaluator, j0.token, stop_at, self.job_budget_s)
                outcomes = [self._guard(lambda: j0.fn(bounded))]
                if isinstance(outcomes[0][1], (ClientDisconnected, DeadlineExceeded)):
                    self.stopped += 1
            else:
                outcomes = self._score(live)
        finally:
            self.busy = False
        seconds = time.perf_counter() - start
        n_poses = sum(j.n_poses for j in live)
        self.batches += 1
        if self._observer is not None and live[0].kind == "score":
            self._observer.observe_batch(len(live), n_poses, seconds)
        for j, (value, exc) in zip(live, outcomes):
            stats = JobStats(queue_wait_ms=1e3 * (start - j.enqueued), compute_ms=1e3 * seconds,
                             batch_requests=len(live), batch_poses=n_poses)
            if self._observer is not None:
                self._observer.observe_job(j.label, stats)
            with self._lock:
                self._pending -= 1
            try:
                j.loop.call_soon_threadsafe(_resolve, j.future, (value, stats), exc)
            except RuntimeError:  # loop already closed: nobody is waiting any more
                pass
        if self._after_job is not None:  # after the answers are out: costs the next job, not this one
            try:
                self._after_job()
            except Exception:  # housekeeping must never fail a job
                log.exception("after-job hook failed")

    @staticmethod
    def _guard(fn: Callable[[], Any]) -> tuple[Any, BaseException | None]:
        try:
            return fn(), None
        except Exception as e:
            if not isinstance(e, (ValueError, EquiGQError)):
                log.exception("inference job failed")
            return None, _as_service_error(e)

    def _score(self, jobs: list[_Job]) -> list[tuple[Any, BaseException | None]]:
        if len(jobs) == 1:
            enc, R, t, crop = jobs[0].args
            return [self._guard(lambda: self.evaluator.score(enc, R, t, crop=crop))]
        value, exc = self._guard(lambda: self.evaluator.score_many([j.args for j in jobs]))
        if exc is None:
            return [(v, None) for v in value]
        # Isolate the culprit: rerun one by one (rare; only after a fused pass failed).
        return [self._score([j])[0] for j in jobs]
