"""In-memory encoder sessions: LRU eviction by a byte budget plus an idle TTL.

A session holds the ``EncodedCrops`` of one observation (crops resampled and centred; the
equivariant features are recomputed cheaply per request by the evaluator or cached inside it)
and the observed scene the planners need (``planners.ObservedScene``: a voxel-downsampled copy of
the cloud with its labels, and the support plane). What counts against the budget is
``service.memory.held_bytes`` of all of it: every buffer the session keeps alive, measured, plus
object overhead (issue 14 D: the crops alone were 72x too low). Dropping sessions calls
``on_free`` so that the allocator can be trimmed (``service.memory.Trimmer``). Touching a session (score,
plan, GET) refreshes both its LRU position and its TTL. Only the event loop calls the store; the
lock is there so that a future caller on another thread cannot corrupt the order silently.
"""
from __future__ import annotations

import contextlib
import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, AsyncIterator, Callable

import numpy as np

from service.errors import PayloadTooLarge, SessionNotFound

__all__ = ["Session", "SessionStore", "LastPlan"]


@dataclass(frozen=True)
class LastPlan:
    """The grasps the latest /plan on a session returned, kept for the session viewer (a few
    hundred bytes per grasp; replaced by the next plan)."""

    method: str
    target_crop: int | None
    matrices: np.ndarray  # (G, 4, 4) float32 T_world_grasp, best first
    scores: np.ndarray  # (G,) float32
    crops: np.ndarray  # (G,) int32
    widths: np.ndarray  # (G,) float32 estimated opening, NaN unknown


@dataclass
class Session:
    """One encoded observation."""

    encoded: Any  # model.EncodedCrops (kept untyped: the store must not import torch)
    centers: np.ndarray  # (K, 3) float32 crop centres, world frame
    n_raw: np.ndarray  # (K,) raw points within r_c
    crop_source: str
    up: np.ndarray  # (3,) unit up vector given at encode time
    weights_id: str
    nbytes: int  # measured: every buffer held (crops, features, scene cloud + labels) + overhead
    scene: Any = None  # planners.ObservedScene: voxel copy of the cloud, labels, support plane
    instances: np.ndarray | None = None  # (K,) instance label each crop is centred on (-1: none)
    idempotency_key: str | None = None  # the client's Idempotency-Key of the /encode that made it
    last_plan: LastPlan | None = None  # what the session viewer draws
    id: str = field(default_factory=lambda: secrets.token_urlsafe(16))
    created_at: float = 0.0
    last_used: float = 0.0

    @property
    def n_crops(self) -> int:
        return len(self.centers)


class SessionStore:
    """LRU by bytes + idle TTL. ``clock`` is injectable so that expiry is testable without sleeping."""

    def __init__(self, budget_bytes: int, ttl_s: float, clock: Callable[[], float] = time.monotonic,
                 on_free: Callable[[], None] | None = None) -> None:
        self.budget_bytes = int(budget_bytes)
        self._on_free = on_free
        self.ttl_s = float(ttl_s)
        self._clock = clock
        self._items: OrderedDict[str, Session] = OrderedDict()
        self._by_key: dict[str, str] = {}  # Idempotency-Key -> session id, for live sessions only
        self.encoding: dict[str, Any] = {}  # Idempotency-Key -> asyncio.Future of an /encode running now
        self._bytes = 0
        self._lock = threading.Lock()
        self.evicted = 0
        self.expired = 0

    # -- queries ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, session_id: object) -> bool:
        return session_id in self._items

    @property
    def bytes_held(self) -> int:
        return self._bytes

    def expires_in(self, s: Session) -> float:
        return max(0.0, self.ttl_s - (self._clock() - s.last_used))

    def age(self, s: Session) -> float:
        return self._clock() - s.created_at

    def idle(self, s: Session) -> float:
        return self._clock() - s.last_used

    # -- mutations -------------------------------------------------------------------------
    def add(self, s: Session) -> list[str]:
        """Store ``s`` (most recently used) and evict least-recently-used sessions over budget.
        Returns the evicted ids. A session larger than the whole budget is refused (413)."""
        if s.nbytes > self.budget_bytes:
            raise PayloadTooLarge(
                f"points: the encoded crops need {s.nbytes} bytes, more than the whole session budget "
                f"({self.budget_bytes} bytes); send fewer crops", field="points")
        now = self._clock()
        s.created_at = s.last_used = now
        evicted: list[str] = []
        with self._lock:
            self._drop_expired(now)
            while self._items and self._bytes + s.nbytes > self.budget_bytes:
                sid = next(iter(self._items))
                self._remove(sid)
                evicted.append(sid)
            self._items[s.id] = s
            self._bytes += s.nbytes
            if s.idempotency_key is not None:
                self._by_key[s.idempotency_key] = s.id
        self.evicted += len(evicted)
        if evicted:
            self._freed()
        return evicted

    def get(self, session_id: str, touch: bool = True) -> Session:
        """The session, refreshed; ``SessionNotFound`` when unknown, expired or evicted."""
        now = self._clock()
        with self._lock:
            s = self._items.get(session_id)
            if s is not None and now - s.last_used > self.ttl_s:
                self._remove(session_id)
                self.expired += 1
                s = None
                self._freed()
            if s is None:
                raise SessionNotFound(
                    f"session_id: no session {session_id!r} (unknown, expired after {self.ttl_s:g} s idle, "
                    f"or evicted); encode the observation again", field="session_id")
            if touch:
                s.last_used = now
                self._items.move_to_end(session_id)
        return s

    def by_idempotency_key(self, key: str) -> Session | None:
        """The live session an earlier ``/encode`` with this key made (refreshed), else None."""
        with self._lock:
            sid = self._by_key.get(key)
        if sid is None:
            return None
        try:
            return self.get(sid)
        except SessionNotFound:
            return None

    def where(self) -> str:
        return "memory"

    @contextlib.asynccontextmanager
    async def claim(self, key: str, wait_s: float) -> AsyncIterator[None]:
        """Nothing to hold: in one process ``encoding`` (the running encodes' futures) already
        makes a repeat of the key wait. The Redis store holds a lease here, across replicas."""
        yield

    def update(self, s: Session) -> None:
        """``s`` was changed in place (its latest plan): nothing to write back in this process."""

    def delete(self, session_id: str) -> None:
        with self._lock:
            if session_id not in self._items:
                raise SessionNotFound(f"session_id: no session {session_id!r}", field="session_id")
            self._remove(session_id)
        self._freed()

    def sweep(self) -> int:
        """Drop every expired session now (the periodic task frees memory of abandoned sessions)."""
        with self._lock:
            n = self._drop_expired(self._clock())
        if n:
            self._freed()
        return n

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._by_key.clear()
            self._bytes = 0
        self._freed()

    def _freed(self) -> None:
        if self._on_free is not None:
            self._on_free()

    # -- internals (lock held) ---------------------------------------------------------------
    def _remove(self, session_id: str) -> None:
        s = self._items.pop(session_id)
        self._bytes -= s.nbytes
        if s.idempotency_key is not None and self._by_key.get(s.idempotency_key) == session_id:
            del self._by_key[s.idempotency_key]

    def _drop_expired(self, now: float) -> int:
        # Oldest-used first, so the scan stops at the first live session.
        dead = []
        for sid, s in self._items.items():
            if now - s.last_used > self.ttl_s:
                dead.append(sid)
            else:
                break
        for sid in dead:
            self._remove(sid)
        self.expired += len(dead)
        return len(dead)
