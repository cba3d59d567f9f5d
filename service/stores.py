"""Where sessions live: the in-process store (default) or Redis, shared by replicas.

``EQUIGQ_SESSION_STORE`` unset -> :class:`service.sessions.SessionStore` (LRU by bytes + idle TTL,
in this process). ``redis://host:port/db`` -> :class:`RedisSessionStore`: every replica pointing
at the same Redis sees the same sessions. Both satisfy :class:`Store`, which is exactly what the
routers, ``service.jobs`` and the metrics call. See service/README.md, "Session stores".

The Redis store keeps a session as one hash ``equigq:s:<id>``:

* ``b``: the session in the binary form of :func:`dumps` (msgpack map, numpy arrays and torch
  tensors as raw little-endian bytes + dtype + shape; no pickle, so a Redis that someone else can
  write to cannot make a replica run code);
* ``p``: the latest plan (the viewer's), kept apart so that a /plan rewrites ~1 kB, not the crops;
* ``v``: a version counter bumped with ``p``; ``c``: creation time (wall clock, seconds).

The hash and the Idempotency-Key index ``equigq:k:<key>`` carry the session's idle TTL (PX), which
every touching access refreshes, as the in-memory store does.

Each replica caches decoded sessions in a small local LRU (``EQUIGQ_SESSION_CACHE_MB``). A cache
hit still costs one pipelined round trip (PEXPIRE or PTTL + HGET v): that refreshes the shared
TTL, and it is how a replica learns that another one deleted the session, that it expired, or
that a newer plan was stored, so a cached entry can never outlive its Redis key. What the cache
saves is the transfer and the decode of the crops and features (the bulk of a session).

Redis unreachable (refused, timed out, loading, read-only) -> :class:`service.errors.StoreUnavailable`
(503 ``store_unavailable`` with Retry-After); never a fall-back to local memory, which would hand
out session ids that the other replicas cannot see.

The calls are synchronous, on the event loop, like the in-memory store's: a local round trip is
~0.1 ms (measured, README), and ``EQUIGQ_SESSION_STORE_TIMEOUT_S`` bounds a stuck one.
"""
from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any, AsyncContextManager, AsyncIterator, Callable, Protocol, runtime_checkable

import msgpack
import numpy as np

from service.errors import Overloaded, PayloadTooLarge, SessionNotFound, StoreUnavailable
from service.sessions import LastPlan, Session, SessionStore

__all__ = ["Store", "RedisSessionStore", "make_store", "dumps", "loads", "FORMAT_VERSION"]

log = logging.getLogger("equigq.service")

#: bumped when the layout of :func:`dumps` changes; a replica treats other versions as absent
#: (404 session_not_found -> the SDK encodes again) rather than misreading them.
FORMAT_VERSION = 1


@runtime_checkable
class Store(Protocol):
    """What the service needs of a session store (both backends)."""

    encoding: dict[str, Any]  # Idempotency-Key -> Future of an /encode running in *this* process
    evicted: int
    expired: int

    def __len__(self) -> int: ...
    @property
    def bytes_held(self) -> int: ...
    def expires_in(self, s: Session) -> float: ...
    def age(self, s: Session) -> float: ...
    def idle(self, s: Session) -> float: ...
    def add(self, s: Session) -> list[str]: ...
    def get(self, session_id: str, touch: bool = True) -> Session: ...
    def by_idempotency_key(self, key: str) -> Session | None: ...
    def claim(self, key: str, wait_s: float) -> AsyncContextManager[None]: ...
    def where(self) -> str: ...
    def update(self, s: Session) -> None: ...
    def delete(self, session_id: str) -> None: ...
    def sweep(self) -> int: ...
    def clear(self) -> None: ...


# -- binary form ---------------------------------------------------------------------------------
def _arr(a: Any) -> dict | None:
    if a is None:
        return None
    a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return {"d": a.dtype.str, "s": list(a.shape), "b": a.tobytes()}


def _unarr(d: dict | None) -> np.ndarray | None:
    if d is None:
        return None
    dt = np.dtype(d["d"])
    if dt.hasobject:  # never: dumps only writes plain dtypes; refuse anything that would unpickle
        raise ValueError("object arrays are not accepted")
    # copy: a view would keep the whole Redis reply alive and be read-only
    return np.frombuffer(d["b"], dtype=dt).reshape(d["s"]).copy()


def _tensor(t: Any) -> dict:
    import torch

    t = t.detach().to("cpu").contiguous()
    # bytes through a uint8 view: works for bfloat16/float16, which numpy cannot hold
    raw = t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b""
    return {"t": str(t.dtype).removeprefix("torch."), "s": list(t.shape), "b": raw}


def _untensor(d: dict) -> Any:
    import torch

    dtype = getattr(torch, d["t"], None)
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"unknown tensor dtype {d['t']!r}")
    if not d["b"]:
        return torch.empty(d["s"], dtype=dtype)
    return torch.frombuffer(bytearray(d["b"]), dtype=dtype).reshape(d["s"])


def _plan_dict(p: LastPlan | None) -> bytes:
    if p is None:
        return b""
    return msgpack.packb({"method": p.method, "target_crop": p.target_crop, "matrices": _arr(p.matrices),
                          "scores": _arr(p.scores), "crops": _arr(p.crops), "widths": _arr(p.widths)})


def _plan_load(raw: bytes | None) -> LastPlan | None:
    if not raw:
        return None
    d = msgpack.unpackb(raw)
    return LastPlan(method=d["method"], target_crop=d["target_crop"], matrices=_unarr(d["matrices"]),
                    scores=_unarr(d["scores"]), crops=_unarr(d["crops"]), widths=_unarr(d["widths"]))


def dumps(s: Session) -> bytes:
    """The session without its plan (see :func:`loads`), as msgpack with raw array bytes."""
    enc, sc = s.encoded, s.scene
    d = {
        "fmt": FORMAT_VERSION, "id": s.id, "crop_source": s.crop_source, "weights_id": s.weights_id,
        "nbytes": int(s.nbytes), "idem": s.idempotency_key, "centers": _arr(s.centers), "n_raw": _arr(s.n_raw),
        "up": _arr(s.up), "instances": _arr(s.instances),
        "enc": {"centers": _arr(enc.centers), "points": _arr(enc.points), "n_raw": _arr(enc.n_raw),
                "features": [_tensor(f) for f in enc.features], "config_name": enc.config_name,
                "encode_s": float(enc.encode_s)},
        "scene": None if sc is None else {
            "points": _arr(sc.points), "labels": _arr(sc.labels), "plane": _arr(sc.plane),
            "plane_source": sc.plane_source, "up": _arr(sc.up), "voxel": float(sc.voxel),
            "n_input": int(sc.n_input), "viewpoint": _arr(sc.viewpoint),
            "timings": {k: float(v) for k, v in sc.timings.items()}},
    }
    return msgpack.packb(d)


def loads(raw: bytes) -> Session:
    """Inverse of :func:`dumps`; ``ValueError`` on another format version or a malformed blob."""
    from model.evaluator import EncodedCrops
    from planners.scene import ObservedScene

    d = msgpack.unpackb(raw)
    if not isinstance(d, dict) or d.get("fmt") != FORMAT_VERSION:
        raise ValueError(f"session format {d.get('fmt') if isinstance(d, dict) else '?'} is not {FORMAT_VERSION}")
    e = d["enc"]
    enc = EncodedCrops(centers=_unarr(e["centers"]), points=_unarr(e["points"]), n_raw=_unarr(e["n_raw"]),
                       features=[_untensor(f) for f in e["features"]], config_name=e["config_name"],
                       encode_s=e["encode_s"])
    sc = d["scene"]
    scene = None if sc is None else ObservedScene(
        points=_unarr(sc["points"]), labels=_unarr(sc["labels"]), plane=_unarr(sc["plane"]),
        plane_source=sc["plane_source"], up=_unarr(sc["up"]), voxel=sc["voxel"], n_input=sc["n_input"],
        viewpoint=_unarr(sc.get("viewpoint")), timings=dict(sc["timings"]))
    return Session(encoded=enc, centers=_unarr(d["centers"]), n_raw=_unarr(d["n_raw"]), crop_source=d["crop_source"],
                   up=_unarr(d["up"]), weights_id=d["weights_id"], nbytes=d["nbytes"], scene=scene,
                   instances=_unarr(d["instances"]), idempotency_key=d["idem"], id=d["id"])


# -- Redis backend -------------------------------------------------------------------------------
# Writes p and bumps v only while the session exists: a plain HSET after expiry would recreate
# the hash without a TTL, an immortal half-session.
_UPDATE_PLAN = """
if redis.call('EXISTS', KEYS[1]) == 0 then return -1 end
redis.call('HSET', KEYS[1], 'p', ARGV[1])
redis.call('PEXPIRE', KEYS[1], ARGV[2])
return redis.call('HINCRBY', KEYS[1], 'v', 1)
"""


class RedisSessionStore:
    """Sessions in Redis, shared by every replica; a local LRU of decoded sessions in front."""

    LEASE_S = 10.0  # Idempotency-Key lease (renewed every third of it while an encode runs)
    LEASE_POLL_S = 0.05

    def __init__(self, url: str, budget_bytes: int, ttl_s: float, cache_bytes: int, timeout_s: float = 0.5,
                 retry_after_s: float = 1.0, on_free: Callable[[], None] | None = None,
                 prefix: str = "equigq") -> None:
        try:
            import redis
            from redis.backoff import NoBackoff
            from redis.retry import Retry
        except ImportError as e:  # Settings validation catches this first; kept for direct use
            raise RuntimeError("EQUIGQ_SESSION_STORE=redis://... needs the 'redis' package: pip install '.[scale]'") from e
        self._errors = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError,
                        redis.exceptions.BusyLoadingError, redis.exceptions.ReadOnlyError)
        self.url = url
        # one immediate retry: after a Redis restart the pooled connections are dead, and the
        # first command on each would otherwise fail although Redis is back
        self._r = redis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s,
                                       retry=Retry(NoBackoff(), 1), retry_on_error=[], health_check_interval=0)
        self._update_plan = self._r.register_script(_UPDATE_PLAN)
        self.budget_bytes = int(budget_bytes)
        self.ttl_s = float(ttl_s)
        self._ttl_ms = max(1, int(round(self.ttl_s * 1000)))
        self._retry_after_s = retry_after_s
        self._prefix = prefix
        self._clock = time.time  # wall clock: created_at is compared across replicas
        # the cache's own TTL is the session's idle TTL: an entry idle that long here is refetched
        self._cache = SessionStore(cache_bytes, ttl_s, clock=self._clock, on_free=on_free)
        self._versions: dict[str, int] = {}
        self.encoding: dict[str, Any] = {}
        self.evicted = 0  # Redis evicts under its own maxmemory policy; nothing counts that here
        self.fetches = 0  # full transfers + decodes (cache misses)
        self.cache_hits = 0

    # -- helpers -----------------------------------------------------------------------------
    def _skey(self, sid: str) -> str:
        return f"{self._prefix}:s:{sid}"

    def _kkey(self, key: str) -> str:
        return f"{self._prefix}:k:{key}"

    def _lkey(self, key: str) -> str:
        return f"{self._prefix}:l:{key}"

    def _call(self, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except self._errors as e:
            log.warning("session store %s unreachable: %s", self.where(), e)
            raise StoreUnavailable(f"session store unreachable ({type(e).__name__}); retry shortly",
                                   retry_after_s=self._retry_after_s) from None

    def where(self) -> str:
        """The store's URL without its password (logs, /ready)."""
        from urllib.parse import urlsplit

        u = urlsplit(self.url)
        return f"{u.scheme}://{u.hostname}:{u.port or 6379}{u.path}"

    def _not_found(self, session_id: str) -> SessionNotFound:
        return SessionNotFound(
            f"session_id: no session {session_id!r} (unknown, expired after {self.ttl_s:g} s idle, "
            f"or evicted); encode the observation again", field="session_id")

    def _cached(self, sid: str) -> Session | None:
        try:
            return self._cache.get(sid)
        except SessionNotFound:
            return None

    def _drop_cached(self, sid: str) -> None:
        self._versions.pop(sid, None)
        try:
            self._cache.delete(sid)
        except SessionNotFound:
            pass

    def _keep(self, s: Session, version: int) -> None:
        created, last = s.created_at, s.last_used
        try:
            self._cache.add(s)
        except PayloadTooLarge:  # bigger than the whole local cache: served uncached
            return
        finally:
            s.created_at, s.last_used = created, last
        self._versions[s.id] = version
        for sid in list(self._versions):
            if sid not in self._cache:  # evicted from the cache by this add
                del self._versions[sid]

    def ping(self) -> None:
        self._call(self._r.ping)

    # -- queries (local numbers: the cache) ---------------------------------------------------
    def __len__(self) -> int:
        return len(self._cache)

    @property
    def bytes_held(self) -> int:
        return self._cache.bytes_held

    @property
    def expired(self) -> int:
        return self._cache.expired

    def expires_in(self, s: Session) -> float:
        return max(0.0, self.ttl_s - (self._clock() - s.last_used))

    def age(self, s: Session) -> float:
        return self._clock() - s.created_at

    def idle(self, s: Session) -> float:
        return self._clock() - s.last_used

    # -- mutations ---------------------------------------------------------------------------
    def add(self, s: Session) -> list[str]:
        if s.nbytes > self.budget_bytes:
            raise PayloadTooLarge(
                f"points: the encoded crops need {s.nbytes} bytes, more than the whole session budget "
                f"({self.budget_bytes} bytes); send fewer crops", field="points")
        now = self._clock()
        s.created_at = s.last_used = now
        blob = dumps(s)
        p = self._r.pipeline(transaction=True)  # MULTI: the hash never exists without its TTL
        p.hset(self._skey(s.id), mapping={"b": blob, "p": _plan_dict(s.last_plan), "v": 1, "c": repr(now)})
        p.pexpire(self._skey(s.id), self._ttl_ms)
        if s.idempotency_key is not None:
            p.set(self._kkey(s.idempotency_key), s.id, px=self._ttl_ms)
        self._call(p.execute)
        self._keep(s, 1)
        return []

    def get(self, session_id: str, touch: bool = True) -> Session:
        """The session, its shared TTL refreshed when ``touch``; ``SessionNotFound`` when absent."""
        k = self._skey(session_id)
        s = self._cached(session_id)
        p = self._r.pipeline(transaction=False)
        if touch:
            p.pexpire(k, self._ttl_ms)
        else:
            p.pttl(k)
        if s is not None:
            p.hget(k, "v")
            if touch and s.idempotency_key is not None:
                p.pexpire(self._kkey(s.idempotency_key), self._ttl_ms)
            alive, v = self._call(p.execute)[:2]
            if not self._alive(alive, touch):
                self._drop_cached(session_id)
                raise self._not_found(session_id)
            self.cache_hits += 1
            if v is not None and int(v) != self._versions.get(session_id):
                raw = self._call(lambda: self._r.hget(k, "p"))
                s.last_plan = _plan_load(raw)
                self._versions[session_id] = int(v)
        else:
            p.hmget(k, ["b", "p", "v", "c"])
            alive, (blob, plan, v, c) = self._call(p.execute)
            if not self._alive(alive, touch) or blob is None:
                raise self._not_found(session_id)
            try:
                s = loads(blob)
                s.last_plan = _plan_load(plan)
            except (ValueError, KeyError, TypeError, msgpack.UnpackException) as e:
                log.warning("session %s in the store is unreadable (%s): answered as absent", session_id, e)
                raise self._not_found(session_id) from None
            self.fetches += 1
            s.created_at = float(c) if c is not None else self._clock()
            self._keep(s, int(v or 0))
            if touch and s.idempotency_key is not None:
                self._call(lambda: self._r.pexpire(self._kkey(s.idempotency_key), self._ttl_ms))
        now = self._clock()
        if touch:
            s.last_used = now
        else:
            s.last_used = now - max(0.0, self.ttl_s - alive / 1000.0)
        return s

    @staticmethod
    def _alive(reply: Any, touch: bool) -> bool:
        # PEXPIRE: 1 set, 0 no key. PTTL: -2 no key, -1 no TTL (not written by us), else ms left.
        return bool(reply) if touch else reply is not None and reply >= 0

    def by_idempotency_key(self, key: str) -> Session | None:
        sid = self._call(lambda: self._r.get(self._kkey(key)))
        if sid is None:
            return None
        try:
            return self.get(sid.decode())
        except SessionNotFound:
            return None

    @contextlib.asynccontextmanager
    async def claim(self, key: str, wait_s: float) -> AsyncIterator[None]:
        """Hold the Idempotency-Key's lease ``equigq:l:<key>`` while this replica encodes it.

        A repeat of the key on another replica waits here (polling, the event loop stays free)
        until the first encode has stored its session or given up, then finds it by its key.
        The lease is short and renewed while held, so a replica that dies mid-encode blocks the
        key for at most ``LEASE_S``, not for the encode's whole time budget. Waiting longer than
        ``wait_s`` (the longest an encode may take) -> 503, which the SDK retries."""
        import redis.exceptions

        lock = self._r.lock(self._lkey(key), timeout=self.LEASE_S, blocking=False, thread_local=False)
        deadline = time.monotonic() + wait_s
        while not self._call(lock.acquire):
            if time.monotonic() > deadline:
                raise Overloaded(f"Idempotency-Key: an /encode with this key is still running on another replica "
                                 f"after {wait_s:g} s; retry shortly", retry_after_s=self._retry_after_s)
            await asyncio.sleep(self.LEASE_POLL_S)
        renew = asyncio.create_task(self._renew(lock))
        try:
            yield
        finally:
            renew.cancel()
            try:
                lock.release()
            except (redis.exceptions.LockError, *self._errors):
                pass  # lease lost (expired, Redis restarted): it frees itself within LEASE_S

    async def _renew(self, lock: Any) -> None:
        import redis.exceptions

        while True:
            await asyncio.sleep(self.LEASE_S / 3)
            try:
                await asyncio.to_thread(lock.reacquire)
            except redis.exceptions.LockNotOwnedError:
                return
            except self._errors as e:
                log.warning("could not renew the Idempotency-Key lease: %s", e)

    def update(self, s: Session) -> None:
        """Store the session's latest plan for every replica (the viewer draws it)."""
        v = self._call(lambda: self._update_plan(keys=[self._skey(s.id)], args=[_plan_dict(s.last_plan), self._ttl_ms]))
        if int(v) < 0:  # expired or deleted while planning: the plan was answered, nothing to keep
            self._drop_cached(s.id)
            return
        self._versions[s.id] = int(v)

    def delete(self, session_id: str) -> None:
        n = self._call(lambda: self._r.delete(self._skey(session_id)))
        self._drop_cached(session_id)
        if not n:
            raise SessionNotFound(f"session_id: no session {session_id!r}", field="session_id")

    def sweep(self) -> int:
        """Local only: Redis expires the shared keys itself."""
        n = self._cache.sweep()
        for sid in [sid for sid in self._versions if sid not in self._cache]:
            del self._versions[sid]
        return n

    def clear(self) -> None:
        """Forget the local cache (shutdown). The shared sessions stay: other replicas serve them."""
        self._cache.clear()
        self._versions.clear()
        self._r.close()


def make_store(settings: Any, on_free: Callable[[], None] | None = None) -> Store:
    if settings.session_store is None:
        return SessionStore(settings.session_budget_bytes, settings.session_ttl_s, on_free=on_free)
    return RedisSessionStore(settings.session_store, settings.session_budget_bytes, settings.session_ttl_s,
                             cache_bytes=int(settings.session_cache_mb * 2**20),
                             timeout_s=settings.session_store_timeout_s, retry_after_s=settings.retry_after_s,
                             on_free=on_free)
