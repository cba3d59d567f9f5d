"""`equigq bench service`: HTTP cost of the service against the in-process evaluator.

Starts ``equigq serve`` in a subprocess on a free loopback port (the real uvicorn stack), then,
interleaving the three modes round by round so that drift on a shared machine hits them alike:

* ``/score`` of ``poses`` poses (default 1,536 = one crop's CEM budget) over HTTP JSON, over
  HTTP msgpack (binary, the SDK default), and ``GraspEvaluator.score`` in this process on the
  same crops and poses;
* ``/encode`` of a ``points``-point cloud (default 20k: table + objects, crops found by clustering)
  over both transports, against ``find_crop_centers`` + ``GraspEvaluator.encode`` in process.

* ``/plan`` on an inline cloud (``plan_crops`` objects of ``bench.plan.bench_scene``, one crop
  each: N_q = 5 by default; CEM at the paper's budget with the service's default scene tests and
  viewpoint) through the SDK (msgpack), against ``planners.plan_cloud`` in this process with the
  same arguments and seed, so both run the same network evaluations (checked: their counts are
  reported side by side).

Overhead = p50(HTTP wall time) / p50(in-process) - 1. The server also reports its own compute
time per request, so ``transport_ms`` = p50(client wall - server compute) isolates what HTTP,
(de)serialisation and validation cost, independent of how noisy the forward pass is.
"""
from __future__ import annotations

import json
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["main"]

ROOT = Path(__file__).resolve().parents[1]


def _scene(n_points: int, rng: np.random.Generator) -> np.ndarray:
    """A table patch with three boxes, ``n_points`` points in total (40 % table)."""
    n_table = int(0.4 * n_points)
    table = np.c_[rng.uniform(-0.3, 0.3, (n_table, 2)), np.zeros(n_table)]
    parts = [table]
    rest = n_points - n_table
    for i, (cx, cy) in enumerate([(-0.15, 0.0), (0.0, 0.1), (0.15, -0.05)]):
        n = rest // 3 + (rest % 3 if i == 2 else 0)
        size = np.array([0.04, 0.05, 0.06])
        u = rng.uniform(-0.5, 0.5, (n, 3)) * size
        face = rng.integers(0, 3, n)
        for a in range(3):
            u[face == a, a] = np.sign(u[face == a, a]) * size[a] / 2
        u[face == 2, 2] = size[2] / 2
        parts.append(u + [cx, cy, size[2] / 2])
    return np.vstack(parts).astype(np.float32)


def _top_down(m: int, center: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    yaw = rng.uniform(0, np.pi, m)
    T = np.zeros((m, 4, 4))
    T[:, 0, 0], T[:, 1, 0] = np.cos(yaw), np.sin(yaw)
    T[:, 0, 1], T[:, 1, 1] = np.sin(yaw), -np.cos(yaw)
    T[:, 2, 2], T[:, 3, 3] = -1.0, 1.0
    T[:, :3, 3] = center + rng.normal(size=(m, 3)) * 0.015
    return T


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, dtype=np.float64)
    return {"p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)), "n": len(a)}


def _start_server(host: str, port: int, env: dict[str, str], log: Path) -> subprocess.Popen:
    import httpx

    full = {k: v for k, v in os.environ.items() if not k.startswith("EQUIGQ_")}
    full.update(env)
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-c", "from cli import app; app()", "serve", "--host", host,
                                 "--port", str(port), "--no-access-log"], cwd=ROOT, env=full, stdout=fh,
                                stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 300
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited ({proc.returncode}); see {log}")
        try:
            if httpx.get(f"http://{host}:{port}/ready", timeout=1).status_code == 200:
                return proc
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"server not ready in 300 s; see {log}")
        time.sleep(0.25)


def _http_stats(wall: list[float], base_p50: float, transport: list[float], compute: list[float]) -> dict[str, Any]:
    """p50/p95 of the HTTP wall times, their overhead over the in-process p50, and what transport
    (client wall - server compute) costs; robust on a noisy machine: what HTTP adds, relative to
    the work itself."""
    st = _pct(wall)
    st["overhead_pct"] = 100.0 * (st["p50_ms"] / base_p50 - 1.0)
    st["transport_p50_ms"] = float(np.percentile(transport, 50))
    st["transport_p95_ms"] = float(np.percentile(transport, 95))
    st["server_compute_p50_ms"] = float(np.percentile(compute, 50))
    st["transport_vs_compute_pct"] = 100.0 * st["transport_p50_ms"] / st["server_compute_p50_ms"]
    return st


def _paired_overhead(http_ms: list[float], inproc_ms: list[float], seed: int = 0) -> dict[str, Any]:
    """What HTTP adds, round by round: the median of the per-round ratios SDK / in-process, with a
    bootstrap 90 % interval over rounds, and the ratio of the two minima. On a VM whose speed drifts
    by more than the 10 % aim between rounds, pairing each SDK call with the in-process call next to
    it (order alternating) cancels the drift that the ratio of two p50s keeps."""
    h, b = np.asarray(http_ms, np.float64), np.asarray(inproc_ms, np.float64)
    ratio = h / b
    rng = np.random.default_rng(seed)
    boot = np.median(ratio[rng.integers(0, len(ratio), size=(2000, len(ratio)))], axis=1)
    lo, hi = np.percentile(boot, [5, 95])
    return {"paired_overhead_pct": float(100.0 * (np.median(ratio) - 1.0)),
            "paired_overhead_ci90_pct": [float(100.0 * (lo - 1.0)), float(100.0 * (hi - 1.0))],
            "min_overhead_pct": float(100.0 * (h.min() / b.min() - 1.0)),
            "ratios": [float(x) for x in ratio]}


def _plan_rounds(ev, client, n_crops: int, rounds: int, warmup: int, say) -> dict[str, Any]:
    """/plan through the SDK vs ``plan_cloud`` in process on one N_q-crop scene, in pairs whose
    order alternates (in-process first on even rounds, SDK first on odd ones)."""
    from bench.admissibility import VIEWPOINT
    from bench.plan import bench_scene
    from planners import plan_cloud

    pts, labels, _ = bench_scene(n_crops)
    plane = np.array([0.0, 0.0, 1.0, 0.0])
    wall = {"plan_inproc": [], "plan_binary": []}
    server, evals = [], {"plan_inproc": [], "plan_binary": []}

    def inproc():
        t0 = time.perf_counter()
        res = plan_cloud(ev, pts, labels=labels, plane=plane, viewpoint=VIEWPOINT, max_crops=n_crops)
        return res, time.perf_counter() - t0

    def http():
        t0 = time.perf_counter()
        plan = client.plan(points=pts, labels=labels, plane=plane, viewpoint=VIEWPOINT)
        dt = time.perf_counter() - t0
        client.delete_session(plan.session)
        return plan, dt

    for r in range(warmup + rounds):
        record = r >= warmup
        if r % 2 == 0:
            (res, dt), (plan, dt_http) = inproc(), http()
        else:
            (plan, dt_http), (res, dt) = http(), inproc()
        if record:
            wall["plan_inproc"].append(1e3 * dt)
            wall["plan_binary"].append(1e3 * dt_http)
            server.append(float(plan.timings["total_ms"]))
            evals["plan_inproc"].append(int(res.evaluations))
            evals["plan_binary"].append(int(plan.evaluations))
        say(f"plan round {r + 1}/{warmup + rounds}{'' if record else ' (warm-up)'}: in-process {dt:.2f} s, "
            f"SDK {dt_http:.2f} s")
    base = _pct(wall["plan_inproc"])
    st = _http_stats(wall["plan_binary"], base["p50_ms"], list(np.subtract(wall["plan_binary"], server)), server)
    st.update(_paired_overhead(wall["plan_binary"], wall["plan_inproc"]))
    base["evaluations"], st["evaluations"] = evals["plan_inproc"], evals["plan_binary"]
    base["n_crops"] = st["n_crops"] = n_crops
    return {"plan_inproc": base, "plan_binary": st}


def main(*, poses: int = 1536, points: int = 20_000, repeats: int = 5, warmup: int = 1,
         weights: str | None = None, config: str = "equigqnet", seed: int = 0, torch_threads: int | None = None,
         host: str = "127.0.0.1", port: int = 0, out: str | None = None, quiet: bool = False,
         plan_crops: int = 5, plan_repeats: int | None = None) -> dict[str, Any]:
    """Run the benchmark; returns (and optionally writes as JSON) every figure it prints."""
    import torch

    from clients import GraspClient
    from model import GraspEvaluator
    from planners import find_crop_centers

    say = (lambda *a: None) if quiet else print
    if torch_threads:
        torch.set_num_threads(torch_threads)
    rng = np.random.default_rng(seed)
    n_poses, n_points = poses, points
    cloud = _scene(n_points, rng)

    ev = GraspEvaluator.load(weights, config=None if weights else config, seed=seed)
    cc = find_crop_centers(cloud, up=(0, 0, 1), crop_radius=ev.crop_radius)
    enc = ev.encode(cloud, cc.centers)
    T = _top_down(n_poses, np.asarray(cc.centers[0], np.float64), rng)
    R, t = T[:, :3, :3].astype(np.float32), T[:, :3, 3].astype(np.float32)

    port = port or _free_port()
    # fp32 like the in-process evaluator it is compared with (and the "dtype" reported), not
    # EQUIGQ_PRECISION=auto's pick of the moment
    env = {"EQUIGQ_MODEL_NAME": config, "EQUIGQ_SEED": str(seed), "EQUIGQ_LOG_LEVEL": "warning",
           "EQUIGQ_PRECISION": "fp32"}
    if weights:
        env["EQUIGQ_WEIGHTS"] = str(weights)
    if torch_threads:
        env["EQUIGQ_TORCH_THREADS"] = str(torch_threads)
    log = Path(os.environ.get("TMPDIR", "/tmp")) / f"equigq-bench-service-{port}.log"
    proc = _start_server(host, port, env, log)
    url = f"http://{host}:{port}"
    machine = {"machine": platform.machine(), "cpu_count": os.cpu_count(), "python": platform.python_version(),
               "torch": torch.__version__, "threads": torch.get_num_threads(), "dtype": "float32",
               "device": str(ev.device), "model": ev.name, "weights_id": ev.weights_id, "n_poses": n_poses,
               "n_points": n_points, "n_crops": len(enc), "repeats": repeats,
               "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}
    say("machine: " + ", ".join(f"{k}={v}" for k, v in machine.items()))

    times: dict[str, list[float]] = {k: [] for k in (
        "score_inproc", "score_binary", "score_json", "encode_inproc", "encode_binary", "encode_json")}
    transport: dict[str, list[float]] = {"score_binary": [], "score_json": [], "encode_binary": [], "encode_json": []}
    compute: dict[str, list[float]] = {k: [] for k in transport}  # server-side worker time per request
    try:
        with GraspClient(url, binary=True, max_retries=0) as cb, GraspClient(url, binary=False, max_retries=0) as cj:
            sb, sj = cb.encode(cloud), cj.encode(cloud)
            for r in range(warmup + repeats):
                record = r >= warmup
                t0 = time.perf_counter()
                ev.score(enc, R, t)
                dt = time.perf_counter() - t0
                if record:
                    times["score_inproc"].append(1e3 * dt)
                for name, c, s in (("score_binary", cb, sb), ("score_json", cj, sj)):
                    t0 = time.perf_counter()
                    scored = c.score(s, T)
                    wall = 1e3 * (time.perf_counter() - t0)
                    if record:
                        times[name].append(wall)
                        transport[name].append(wall - scored.timings["compute_ms"])
                        compute[name].append(scored.timings["compute_ms"])
                t0 = time.perf_counter()
                cc2 = find_crop_centers(cloud, up=(0, 0, 1), crop_radius=ev.crop_radius)
                ev.encode(cloud, cc2.centers)
                dt = time.perf_counter() - t0
                if record:
                    times["encode_inproc"].append(1e3 * dt)
                for name, c in (("encode_binary", cb), ("encode_json", cj)):
                    t0 = time.perf_counter()
                    s = c.encode(cloud)
                    wall = 1e3 * (time.perf_counter() - t0)
                    c.delete_session(s)
                    if record:
                        times[name].append(wall)
                        transport[name].append(wall - s.timings["compute_ms"])
                        compute[name].append(s.timings["compute_ms"])
                say(f"round {r + 1}/{warmup + repeats}{'' if record else ' (warm-up)'} done")
            plan_modes = (_plan_rounds(ev, cb, plan_crops, plan_repeats or repeats, warmup, say)
                          if plan_crops > 0 else {})
    finally:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()

    results: dict[str, Any] = {"machine": machine, "modes": {}}
    for kind in ("score", "encode"):
        base = _pct(times[f"{kind}_inproc"])
        results["modes"][f"{kind}_inproc"] = base
        for tr in ("binary", "json"):
            name = f"{kind}_{tr}"
            results["modes"][name] = _http_stats(times[name], base["p50_ms"], transport[name], compute[name])
    results["modes"].update(plan_modes)
    say(f"\n{'mode':<16}{'p50 ms':>10}{'p95 ms':>10}{'wall ovh':>10}{'transport p50':>15}{'p95':>9}"
        f"{'server p50':>12}{'transport/compute':>19}")
    for name, st in results["modes"].items():
        if "overhead_pct" not in st:
            say(f"{name:<16}{st['p50_ms']:>10.1f}{st['p95_ms']:>10.1f}")
            continue
        say(f"{name:<16}{st['p50_ms']:>10.1f}{st['p95_ms']:>10.1f}{st['overhead_pct']:>+9.1f}%"
            f"{st['transport_p50_ms']:>12.1f} ms{st['transport_p95_ms']:>9.1f}{st['server_compute_p50_ms']:>12.1f}"
            f"{st['transport_vs_compute_pct']:>18.2f}%")
    if "plan_binary" in results["modes"]:
        pb = results["modes"]["plan_binary"]
        lo, hi = pb["paired_overhead_ci90_pct"]
        say(f"/plan paired (median of per-round SDK / in-process): {pb['paired_overhead_pct']:+.1f} % "
            f"(90 % CI {lo:+.1f} .. {hi:+.1f} %), minima {pb['min_overhead_pct']:+.1f} %")
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--poses", type=int, default=1536)
    p.add_argument("--points", type=int, default=20_000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--weights", default=None)
    p.add_argument("--config", default="equigqnet")
    p.add_argument("--torch-threads", type=int, default=None)
    p.add_argument("--plan-crops", type=int, default=5, help="N_q of the /plan comparison (0: skip it)")
    p.add_argument("--plan-repeats", type=int, default=None, help="timed /plan rounds (default: --repeats)")
    p.add_argument("--out", default=None, help="write the results as JSON")
    a = p.parse_args()
    main(poses=a.poses, points=a.points, repeats=a.repeats, warmup=a.warmup, weights=a.weights,
         config=a.config, torch_threads=a.torch_threads, out=a.out, plan_crops=a.plan_crops,
         plan_repeats=a.plan_repeats)
