"""A service for the harness to talk to when no ``--url`` is given: ``equigq serve`` in a child
process on a free loopback port.

A child process rather than a thread: the harness process then never imports torch (the SDK is
its only way to the model, as it would be on a robot), and one evaluator's server can be stopped
and the next one started with other ``EQUIGQ_*`` settings.
"""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator

import httpx

__all__ = ["LocalServer", "local_server", "free_port"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalServer:
    def __init__(self, proc: subprocess.Popen, url: str, log: Path) -> None:
        self.proc, self.url, self.log = proc, url, log

    def output(self) -> str:
        return self.log.read_text(errors="replace")


@contextlib.contextmanager
def local_server(env: dict[str, str] | None = None, startup_s: float = 300.0, nice: int = 0,
                 log_dir: str | os.PathLike | None = None) -> Iterator[LocalServer]:
    """Start ``equigq serve`` with ``env`` (``EQUIGQ_*`` values; the caller's own ``EQUIGQ_*``
    variables are not inherited, so a run is described by what it passes) and wait for ``/ready``.
    SIGTERM on exit: the server drains and stops; if this process dies first (SIGKILL, or SIGTERM
    with no handler), the kernel stops the server too. Call it from the main thread: the server
    also ends with the thread that started it."""
    port = free_port()
    log_dir = Path(log_dir or tempfile.mkdtemp(prefix="equigq-replay-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    log = log_dir / f"server-{port}.log"
    full_env = {k: v for k, v in os.environ.items() if not k.startswith("EQUIGQ_")}
    full_env.update(env or {})
    # the server ends with this process, however it ends (sim/lifetime.py)
    boot = f"from sim.lifetime import die_with_parent; die_with_parent({os.getpid()}); from cli import app; app()"
    cmd = [sys.executable, "-c", boot, "serve", "--host", "127.0.0.1", "--port", str(port),
           "--no-access-log"]
    if nice:
        cmd = ["nice", "-n", str(int(nice)), *cmd]
    root = Path(__file__).resolve().parents[2]
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, cwd=root, env=full_env, stdout=fh, stderr=subprocess.STDOUT)
    server = LocalServer(proc, f"http://127.0.0.1:{port}", log)
    try:
        deadline = time.monotonic() + startup_s
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited with {proc.returncode}:\n{server.output()[-4000:]}")
            try:
                if httpx.get(server.url + "/ready", timeout=2.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"server not ready after {startup_s} s:\n{server.output()[-4000:]}")
            time.sleep(0.25)
        yield server
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
