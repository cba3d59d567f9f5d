"""Test data and a real-uvicorn launcher shared by tests/service and tests/clients."""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import httpx
import numpy as np

from model.pose import rt_to_poses

ROOT = Path(__file__).resolve().parents[2]


#: PlanRequest.admissibility with the scene tests off: the paper's planner. Tests of the model's
#: ranking on synthetic blobs (no graspable object) use it.
NO_SCENE_TESTS = {"table": False, "free_space": False, "unseen": False}


def box_on_table(rng: np.random.Generator, center=(0.0, 0.0), n_table: int = 1500, n_box: int = 800,
                 size=(0.04, 0.06, 0.05)) -> np.ndarray:
    """A table patch (z = 0) with one box on it: a cloud that clustering turns into one crop."""
    table = np.c_[rng.uniform(-0.25, 0.25, (n_table, 2)), np.zeros(n_table)]
    sx, sy, sz = size
    u = rng.uniform(-0.5, 0.5, (n_box, 3)) * [sx, sy, sz]
    face = rng.integers(0, 3, n_box)
    u[face == 0, 0] = np.sign(u[face == 0, 0]) * sx / 2
    u[face == 1, 1] = np.sign(u[face == 1, 1]) * sy / 2
    u[face == 2, 2] = sz / 2
    box = u + [center[0], center[1], sz / 2]
    return np.vstack([table, box]).astype(np.float32)


def blob(rng: np.random.Generator, n: int = 1500, center=(0.0, 0.0, 0.0), sigma: float = 0.03) -> np.ndarray:
    return (rng.normal(size=(n, 3)) * sigma + center).astype(np.float32)


def top_down_poses(rng: np.random.Generator, m: int, center=(0.0, 0.0, 0.0), spread: float = 0.01) -> np.ndarray:
    """(m, 4, 4) poses approaching straight down (z = -up) with random yaw, near ``center``."""
    yaw = rng.uniform(0, np.pi, m)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((m, 3, 3))
    R[:, 0, 0], R[:, 1, 0] = c, s  # x: closing axis in the table plane
    R[:, 0, 1], R[:, 1, 1] = s, -c  # y = z x x
    R[:, 2, 2] = -1.0  # z: approach, downwards
    t = np.asarray(center) + rng.normal(size=(m, 3)) * spread
    return rt_to_poses(R, t)


def tiny_checkpoint(path: Path) -> Path:
    """A real EquiGQNet-architecture checkpoint, shrunk (64 points, k = 4, narrow widths) so that the
    service tests run in seconds on two shared CPU cores; loaded through the normal weights path."""
    if path.exists():
        return path
    import torch

    from model.config import ModelConfig
    from model.evaluator import GraspEvaluator
    from model.network import build_network

    cfg = ModelConfig(name="tiny-test", n_points=64, k=4, prop_widths=(4, 4, 4), maf_widths=(8, 8, 8, 8),
                      proj_dim=32, head_widths=(32, 16), description="shrunk EquiGQNet for service tests")
    torch.manual_seed(0)
    GraspEvaluator(build_network(cfg), cfg, "tiny-test").save(path)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``equigq serve`` in a subprocess on a free loopback port."""

    def __init__(self, proc: subprocess.Popen, url: str, log: Path) -> None:
        self.proc, self.url, self.log = proc, url, log

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def terminate(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)


def wait_ready(url: str, proc: subprocess.Popen, deadline: float, output, every_s: float = 0.2) -> None:
    """Until ``url``/ready answers 200; RuntimeError with the process's ``output()`` when it exits
    or ``deadline`` (monotonic) passes."""
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}:\n{output()}")
        try:
            if httpx.get(url + "/ready", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"{url}/ready not 200 in time:\n{output()}")
        time.sleep(every_s)


@contextlib.contextmanager
def uvicorn_server(tmp: Path, env: dict[str, str] | None = None, startup_s: float = 120.0,
                   port: int | None = None) -> Iterator[Server]:
    port = port or free_port()
    log = tmp / f"server-{port}.log"
    full_env = {k: v for k, v in os.environ.items() if not k.startswith("EQUIGQ_")}
    # fp32 unless a test asks: EQUIGQ_PRECISION=auto decides by timing, so scores would depend on the load
    full_env.update({"EQUIGQ_LOG_LEVEL": "info", "EQUIGQ_PRECISION": "fp32", **(env or {})})
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-c", "from cli import app; app()", "serve", "--host", "127.0.0.1",
                                 "--port", str(port), "--no-access-log"], cwd=ROOT, env=full_env, stdout=fh,
                                stderr=subprocess.STDOUT)
    server = Server(proc, f"http://127.0.0.1:{port}", log)
    try:
        wait_ready(server.url, proc, time.monotonic() + startup_s, server.output)
        yield server
    finally:
        server.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class RedisProc:
    """One redis-server without persistence, so that a restart really loses every session."""

    def __init__(self) -> None:
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        import redis

        self.proc = subprocess.Popen(["redis-server", "--port", str(self.port), "--bind", "127.0.0.1",
                                      "--save", "", "--appendonly", "no"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        r = self.client()
        for _ in range(200):
            try:
                r.ping()
                return
            except redis.exceptions.ConnectionError:
                time.sleep(0.02)
        raise RuntimeError("redis-server did not start")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def client(self):
        import redis

        return redis.Redis.from_url(self.url)

    def session_keys(self) -> set[bytes]:
        return set(self.client().scan_iter("equigq:s:*"))
