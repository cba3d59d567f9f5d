"""Child processes that end with the process that started them.

A parent stopped by SIGTERM (``timeout``, ``kill``, systemd) or SIGKILL runs no ``finally`` block
and no ``with`` exit, so a process pool's workers and the replay cell's local servers it started
used to live on: a data-generation worker orphaned this way kept a core busy on a scene nobody
would collect (2026-12-19). On Linux the kernel can send the child a signal when its parent
exits (``prctl(PR_SET_PDEATHSIG)``); elsewhere these helpers do nothing and the old behaviour
stays.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys

__all__ = ["die_with_parent"]

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> None:
    """Ask the kernel to send ``sig`` to this process when its parent exits; call it first thing
    in the child (a pool ``initializer``, a ``Popen`` ``preexec_fn``). ``parent_pid``: the pid the
    parent had when it started this child; if the parent is already gone (the child now belongs to
    another process), ``sig`` is sent at once, as it would have been.

    Linux sends the signal when the *thread* that forked the child ends, so start such children
    from a thread that lives as long as they should (the main thread, here)."""
    if parent_pid <= 0:
        raise ValueError(f"parent_pid: expected a process id > 0, got {parent_pid}")
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), sig)
