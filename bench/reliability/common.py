"""Helpers shared by the reliability runs: a real server with small limits, RSS, percentiles."""
from __future__ import annotations

import contextlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

import numpy as np

# the same launcher and shrunk checkpoint as the service tests: one way to start `equigq serve`
from tests.service.helpers import Server, free_port, tiny_checkpoint, uvicorn_server

ROOT = Path(__file__).resolve().parents[2]
WORK = Path(tempfile.gettempdir()) / "equigq-reliability"

__all__ = ["ROOT", "WORK", "Server", "free_port", "tiny_weights", "serve", "rss_mb", "pct", "log", "machine",
           "write_summary"]


def tiny_weights() -> Path:
    """The shrunk EquiGQNet checkpoint of the service tests: cases stay fast, code paths are the real ones."""
    WORK.mkdir(parents=True, exist_ok=True)
    return tiny_checkpoint(WORK / "tiny-test.pt")


@contextlib.contextmanager
def serve(env: dict[str, str], port: int | None = None, startup_s: float = 180.0) -> Iterator[Server]:
    WORK.mkdir(parents=True, exist_ok=True)
    with uvicorn_server(WORK, env, startup_s=startup_s, port=port) as s:
        yield s


def rss_mb(pid: int) -> float:
    # /proc rather than psutil: the SDK-side environment need not have psutil
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


_T0 = time.monotonic()


def log(msg: str) -> None:
    print(f"[{time.monotonic() - _T0:7.1f}s] {msg}", flush=True)


def machine() -> dict[str, Any]:
    cpu = platform.processor() or "unknown"
    with contextlib.suppress(OSError):
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "cpu": cpu, "cores": os.cpu_count(),
            "python": platform.python_version(), "load_avg_1m": round(os.getloadavg()[0], 2),
            "argv": " ".join([Path(sys.executable).name, *sys.argv])}


def write_summary(summary: dict[str, Any], out: str | None) -> None:
    text = json.dumps(summary, indent=2, default=str)
    print(text, flush=True)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text + "\n")


def run_quiet(cmd: list[str]) -> str:
    return subprocess.run(cmd, capture_output=True, text=True).stdout
