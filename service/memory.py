"""What sessions really cost, and giving freed memory back to the OS.

Two measurements behind issue 14 D (2,000 small encodes: 15 kB counted per session, RSS +1.1 MB
per session, returned only by ``malloc_trim(0)``), re-measured here with the shipped model
(300 one-crop encodes of 2,000-point clouds): a session *holds* ~47 kB, RSS grows ~0.9 MB per
session, and trimming after every encode brings that to ~51 kB. So the surplus is not held by
the session: it is glibc heap fragmentation. Each encode's large temporaries are freed, but the
small long-lived allocations made meanwhile (tensor headers, the session's arrays) split the
freed holes, so the next encode's temporaries no longer fit and the heap grows. glibc returns
only the top of the heap by itself; ``malloc_trim`` also releases free pages in the middle.

Hence two parts:

* :func:`held_bytes` measures the buffers a session keeps alive (numpy arrays through their
  ``.base`` chain to the owning buffer, torch tensors through their storage; shared buffers once),
  plus allocator and object overheads. That is what the store's budget counts.
* :class:`Trimmer` calls ``malloc_trim(0)`` when RSS has grown more than ``slack_bytes`` since the
  last trim, or when sessions were dropped, so that RSS tracks what the sessions hold (measured
  1.8-2.8 ms per trim at 300 sessions). Off glibc it does nothing and says so.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import threading
import time
from typing import Any, Iterable

__all__ = ["held_bytes", "rss_bytes", "Trimmer", "SESSION_OVERHEAD_BYTES"]

log = logging.getLogger("equigq.service")

#: Python objects around the buffers (the Session, ndarray and tensor headers, the scene, dicts):
#: an estimate (not measured separately; the RSS-vs-count test bounds the whole).
SESSION_OVERHEAD_BYTES = 4096
#: glibc serves allocations from 128 KiB up with their own mmap (page-rounded) and prefixes the
#: others with a 16-byte header.
_MMAP_THRESHOLD = 128 * 1024
_PAGE = os.sysconf("SC_PAGESIZE") if hasattr(os, "sysconf") else 4096


def _buffer(obj: Any) -> tuple[int, int] | None:
    """(address, bytes) of the allocation that keeps ``obj``'s data alive, or None."""
    storage = getattr(obj, "untyped_storage", None)
    if callable(storage):  # a torch tensor (duck-typed: the store never imports torch)
        st = storage()
        return int(st.data_ptr()), int(st.nbytes())
    if hasattr(obj, "__array_interface__") and hasattr(obj, "base"):
        root = obj
        while getattr(root, "base", None) is not None and hasattr(root.base, "__array_interface__"):
            root = root.base
        base = getattr(root, "base", None)
        if isinstance(base, (bytes, bytearray, memoryview)):  # np.frombuffer on a request body
            return id(base), len(base)
        return int(root.__array_interface__["data"][0]), int(root.nbytes)
    return None


def _walk(obj: Any, seen_objs: set[int], out: dict[int, int], depth: int = 0) -> None:
    if obj is None or depth > 6 or id(obj) in seen_objs or isinstance(obj, (str, bytes, int, float, bool)):
        return
    seen_objs.add(id(obj))
    buf = _buffer(obj)
    if buf is not None:
        out[buf[0]] = max(out.get(buf[0], 0), buf[1])
        return
    if isinstance(obj, dict):
        children: Iterable[Any] = obj.values()
    elif isinstance(obj, (list, tuple, set, frozenset)):
        children = obj
    elif hasattr(obj, "__dict__"):
        children = vars(obj).values()
    else:
        return
    for c in children:
        _walk(c, seen_objs, out, depth + 1)


def held_bytes(*objs: Any) -> int:
    """Bytes of every array/tensor buffer reachable from ``objs`` (attributes, lists, dicts),
    each buffer once, with allocator rounding, plus :data:`SESSION_OVERHEAD_BYTES`."""
    bufs: dict[int, int] = {}
    seen: set[int] = set()
    for o in objs:
        _walk(o, seen, bufs)
    total = SESSION_OVERHEAD_BYTES
    for n in bufs.values():
        total += -(-n // _PAGE) * _PAGE if n >= _MMAP_THRESHOLD else n + 16
    return int(total)


def rss_bytes() -> int:
    """Resident set size of this process (Linux ``/proc``; elsewhere the peak from ``resource``)."""
    try:
        with open("/proc/self/statm", "rb") as fh:
            return int(fh.read().split()[1]) * _PAGE
    except (OSError, IndexError, ValueError):
        import resource
        import sys

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(peak if sys.platform == "darwin" else peak * 1024)


def _malloc_trim() -> Any:
    if os.name != "posix":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        fn = libc.malloc_trim
    except (OSError, AttributeError):  # musl, macOS: no malloc_trim
        return None
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


class Trimmer:
    """Gives free heap pages back when RSS crept up by ``slack_bytes`` or sessions were freed.
    Thread-safe; :meth:`maybe_trim` is cheap when there is nothing to do (one ``/proc`` read)."""

    def __init__(self, slack_bytes: int) -> None:
        self.slack_bytes = int(slack_bytes)
        self._trim = _malloc_trim()
        self._lock = threading.Lock()
        self._freed = False
        self._last_rss = rss_bytes()
        self.trims = 0
        self.released_bytes = 0
        self.seconds = 0.0
        if self._trim is None:
            log.info("malloc_trim unavailable (not glibc): freed session memory returns as the allocator decides")

    @property
    def available(self) -> bool:
        return self._trim is not None

    def freed(self) -> None:
        """Sessions were dropped: trim at the next opportunity."""
        self._freed = True

    def maybe_trim(self) -> bool:
        if self._trim is None:
            return False
        rss = rss_bytes()
        if not self._freed and rss - self._last_rss < self.slack_bytes:
            return False
        with self._lock:
            self._freed = False
            t0 = time.perf_counter()
            self._trim(0)
            self.seconds += time.perf_counter() - t0
            after = rss_bytes()
            self.trims += 1
            self.released_bytes += max(0, rss - after)
            self._last_rss = after
        return True
