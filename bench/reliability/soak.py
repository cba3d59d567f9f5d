"""Soak runs against a live ``equigq serve`` (issue 14), one part per ``--part``:

* ``churn``     N sessions encoded (SDK, binary) through a small ``EQUIGQ_SESSION_BUDGET_MB``; the
                server's RSS sampled from /proc every 0.2 s; growth above the warmed-up idle
                process compared with the budget (target: peak growth <= 1.2 x budget).
* ``slowloris`` many connections sending their headers at 1 byte/s (and some their bodies), all
                from one selector loop; each must get 408 JSON and be closed within the
                documented timeout (+ 1 s) while /health p95 stays < 100 ms.
* ``restart``   several SDK callers with default settings score and plan in a loop while the
                server is killed (-9) and restarted on the same port, twice; no exception may
                reach a caller (each lost session is re-encoded by the SDK).
* ``robots``    20 robot clients (encode, score, plan, delete) for a fixed time; 0 errors.

    python -m bench.reliability.soak --part all --out bench/out/reliability/soak.json

All parts serve the shrunk test checkpoint (the real code paths at a fraction of the compute, so a
2-core box can drive many clients); the settings each part changes are printed and recorded.
"""
from __future__ import annotations

import argparse
import re
import selectors
import socket
import threading
import time
from typing import Any

import httpx
import numpy as np

from bench.reliability.common import free_port, log, machine, pct, rss_mb, serve, tiny_weights, write_summary
from clients import GraspClient
from tests.service.helpers import NO_SCENE_TESTS, blob, box_on_table, top_down_poses


def _metric(text: str, name: str) -> float:
    m = re.search(rf"^{name} (\S+)$", text, re.M)
    return float(m.group(1)) if m else float("nan")


def _env(**kw: Any) -> dict[str, str]:
    env = {"EQUIGQ_WEIGHTS": str(tiny_weights()), "EQUIGQ_WARMUP": "false", "EQUIGQ_LOG_LEVEL": "warning"}
    env.update({f"EQUIGQ_{k.upper()}": str(v) for k, v in kw.items()})
    return env


# -- (a) session churn ------------------------------------------------------------------------------
def _churn_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    # spread out so that the 3 mm scene copy keeps most points (~160 kB per session at 10k points)
    return np.c_[rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0, 0.2, n)].astype(np.float32)


def churn(sessions: int = 5000, budget_mb: float = 64.0, trim_slack_mb: float = 8.0, points: int = 10_000,
          clients: int = 2) -> dict[str, Any]:
    env = _env(session_budget_mb=budget_mb, trim_slack_mb=trim_slack_mb)
    log(f"churn: {sessions} sessions, budget {budget_mb} MB, trim slack {trim_slack_mb} MB, {points} points each")
    with serve(env, port=free_port()) as srv:
        pid = srv.proc.pid
        with GraspClient(srv.url) as c:
            rng = np.random.default_rng(0)
            for _ in range(3):  # allocator and torch warm-up: "idle" is the process after its first calls
                c.delete_session(c.encode(_churn_cloud(rng, points), centers=[[0, 0, 0.1]], plane=[0, 0, 1, 0]))
            time.sleep(1.0)
            idle = rss_mb(pid)
        samples: list[tuple[float, float]] = []
        stop = threading.Event()

        def sampler() -> None:
            t0 = time.monotonic()
            while not stop.is_set():
                samples.append((time.monotonic() - t0, rss_mb(pid)))
                stop.wait(0.2)

        done = [0]
        errors: list[str] = []
        lock = threading.Lock()

        def worker(k: int) -> None:
            r = np.random.default_rng(100 + k)
            with GraspClient(srv.url) as c:
                for _ in range(sessions // clients + (k < sessions % clients)):
                    try:
                        c.encode(_churn_cloud(r, points), centers=[[0, 0, 0.1]], plane=[0, 0, 1, 0])
                    except Exception as e:  # counted: the target is 0
                        errors.append(repr(e))
                    with lock:
                        done[0] += 1
                        if done[0] % 250 == 0:
                            log(f"churn: {done[0]}/{sessions} sessions, RSS {samples[-1][1]:.0f} MB "
                                f"(idle {idle:.0f} MB, +{samples[-1][1] - idle:.0f} MB)")

        th = threading.Thread(target=sampler, daemon=True)
        th.start()
        t0 = time.monotonic()
        workers = [threading.Thread(target=worker, args=(k,)) for k in range(clients)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        wall = time.monotonic() - t0
        time.sleep(1.0)
        stop.set()
        th.join()
        m = httpx.get(srv.url + "/metrics").text
    rss = [r for _, r in samples]
    peak = max(rss)
    # the second half: after the budget has filled, growth must have stopped
    late = rss[len(rss) // 2:]
    res = {
        "sessions": sessions, "budget_mb": budget_mb, "trim_slack_mb": trim_slack_mb, "points_per_session": points,
        "clients": clients, "errors": len(errors), "error_examples": errors[:3], "wall_s": round(wall, 1),
        "sessions_per_s": round(sessions / wall, 1), "idle_rss_mb": round(idle, 1), "peak_rss_mb": round(peak, 1),
        "final_rss_mb": round(rss[-1], 1), "peak_growth_mb": round(peak - idle, 1),
        "final_growth_mb": round(rss[-1] - idle, 1), "peak_growth_over_budget": round((peak - idle) / budget_mb, 3),
        "second_half_rss_range_mb": [round(min(late), 1), round(max(late), 1)],
        "session_bytes_mb_end": round(_metric(m, "equigq_session_bytes") / 2**20, 1),
        "sessions_end": _metric(m, "equigq_sessions"), "evictions": _metric(m, "equigq_session_evictions"),
        "malloc_trims": _metric(m, "equigq_malloc_trims"),
        "rss_samples_every_s": 0.2, "rss_curve_mb": [round(r, 1) for r in rss[:: max(1, len(rss) // 60)]],
    }
    res["ok"] = res["errors"] == 0 and res["peak_growth_mb"] <= 1.2 * budget_mb
    log(f"churn: idle {idle:.0f} MB, peak {peak:.0f} MB (+{peak - idle:.0f} MB = {res['peak_growth_over_budget']:.2f} x "
        f"budget), {res['evictions']:.0f} evictions, {len(errors)} errors -> {'PASS' if res['ok'] else 'FAIL'}")
    return res


# -- (b) slow-loris -----------------------------------------------------------------------------------
def slowloris(conns: int = 200, body_conns: int = 20, header_timeout_s: float = 10.0,
              body_timeout_s: float = 10.0) -> dict[str, Any]:
    env = _env(body_timeout_s=body_timeout_s)  # header timeout: the documented default
    if header_timeout_s != 10.0:
        env["EQUIGQ_HEADER_TIMEOUT_S"] = str(header_timeout_s)
    log(f"slowloris: {conns} header trickles + {body_conns} body trickles at 1 byte/s; header timeout "
        f"{header_timeout_s} s, body timeout {body_timeout_s} s")
    head = b"GET /health HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 400
    body_head = (b"POST /encode HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 5000\r\n\r\n")
    with serve(env, port=free_port()) as srv:
        host, port = srv.url.removeprefix("http://").split(":")
        sel = selectors.DefaultSelector()
        state: dict[socket.socket, dict[str, Any]] = {}
        for i in range(conns + body_conns):
            s = socket.create_connection((host, int(port)))
            s.setblocking(False)
            is_body = i >= conns
            # a body trickler sends its headers at once: its clock is the body deadline
            if is_body:
                s.sendall(body_head)
            state[s] = {"kind": "body" if is_body else "headers", "t0": time.monotonic(), "sent": 0,
                        "got": b"", "closed": None, "payload": b"[" * 5000 if is_body else head}
            sel.register(s, selectors.EVENT_READ)
        lat: list[float] = []
        stop = threading.Event()

        def health() -> None:
            with httpx.Client(base_url=srv.url, timeout=5) as c:
                while not stop.is_set():
                    t = time.perf_counter()
                    ok = c.get("/health").status_code == 200
                    lat.append(time.perf_counter() - t if ok else float("inf"))
                    stop.wait(0.05)

        th = threading.Thread(target=health)
        th.start()
        limit = max(header_timeout_s, body_timeout_s) + 5
        next_tick = time.monotonic()
        t_start = time.monotonic()
        while any(v["closed"] is None for v in state.values()) and time.monotonic() - t_start < limit:
            now = time.monotonic()
            if now >= next_tick:  # one more byte on every open connection, once a second
                next_tick += 1.0
                for s, v in state.items():
                    if v["closed"] is None and v["sent"] < len(v["payload"]):
                        try:
                            s.send(v["payload"][v["sent"]:v["sent"] + 1])
                            v["sent"] += 1
                        except OSError:
                            pass
            for key, _ in sel.select(timeout=0.05):
                s = key.fileobj
                v = state[s]
                try:
                    chunk = s.recv(65536)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    chunk = b""
                if chunk:
                    v["got"] += chunk
                else:
                    v["closed"] = time.monotonic() - v["t0"]
                    sel.unregister(s)
            if int(now - t_start) % 5 == 0 and now - t_start > 1 and abs(now - next_tick + 1.0) < 0.06:
                log(f"slowloris: {now - t_start:4.1f} s, {sum(v['closed'] is not None for v in state.values())}/"
                    f"{len(state)} closed, /health p95 {pct(lat, 95) * 1000:.1f} ms over {len(lat)}")
        stop.set()
        th.join()
        for s in state:
            s.close()
    out: dict[str, Any] = {"header_timeout_s": header_timeout_s, "body_timeout_s": body_timeout_s}
    for kind, timeout in (("headers", header_timeout_s), ("body", body_timeout_s)):
        rows = [v for v in state.values() if v["kind"] == kind]
        closed = [v["closed"] for v in rows if v["closed"] is not None]
        got408 = sum(v["got"].startswith(b"HTTP/1.1 408") and b'"request_timeout"' in v["got"] for v in rows)
        out[kind] = {"connections": len(rows), "closed": len(closed), "answered_408_json": got408,
                     "closed_after_s_min": round(min(closed), 2) if closed else None,
                     "closed_after_s_max": round(max(closed), 2) if closed else None,
                     "all_within_timeout_plus_1s": len(closed) == len(rows) and max(closed) <= timeout + 1.0,
                     "bytes_sent_max": max(v["sent"] for v in rows)}
    out["health_requests"] = len(lat)
    out["health_p50_ms"] = round(pct(lat, 50) * 1000, 1)
    out["health_p95_ms"] = round(pct(lat, 95) * 1000, 1)
    out["health_max_ms"] = round(max(lat) * 1000, 1)
    out["ok"] = (out["health_p95_ms"] < 100 and all(out[k]["all_within_timeout_plus_1s"] for k in ("headers", "body"))
                 and all(out[k]["answered_408_json"] == out[k]["connections"] for k in ("headers", "body")))
    log(f"slowloris: headers closed after {out['headers']['closed_after_s_min']}-{out['headers']['closed_after_s_max']} s "
        f"({out['headers']['answered_408_json']}/{conns} 408), bodies {out['body']['closed_after_s_min']}-"
        f"{out['body']['closed_after_s_max']} s ({out['body']['answered_408_json']}/{body_conns} 408), /health p95 "
        f"{out['health_p95_ms']} ms -> {'PASS' if out['ok'] else 'FAIL'}")
    return out


# -- (c) kill -9 + restart under SDK load -----------------------------------------------------------------
def restart(callers: int = 4, kills: int = 2, up_s: float = 12.0, down_s: float = 1.0) -> dict[str, Any]:
    env = _env()
    port = free_port()
    log(f"restart: {callers} SDK callers (default retry settings), {kills} kill -9 + restart, port {port}")
    stop = threading.Event()
    first_up = threading.Event()
    outages: list[dict[str, float]] = []

    def controller() -> None:
        for k in range(kills + 1):
            with serve(env, port=port) as srv:
                if outages:
                    outages[-1]["ready_after_s"] = round(time.monotonic() - outages[-1]["t_kill"], 2)
                first_up.set()
                if k == kills:
                    stop.wait(up_s)
                    stop.set()
                    return
                time.sleep(up_s)
                srv.proc.kill()  # kill -9: no drain, no goodbye
                srv.proc.wait()
                outages.append({"t_kill": time.monotonic()})
                log(f"restart: killed the server ({k + 1}/{kills})")
            time.sleep(down_s)

    stats = [{"calls": 0, "exceptions": [], "reencodes": 0, "longest_call_s": 0.0} for _ in range(callers)]

    def caller(k: int) -> None:
        rng = np.random.default_rng(k)
        cloud = blob(rng)
        poses = top_down_poses(rng, 32)
        first_up.wait(300)
        with GraspClient(f"http://127.0.0.1:{port}") as c:
            try:
                session = c.encode(cloud, centers=[[0, 0, 0]])
            except Exception as e:
                stats[k]["exceptions"].append(repr(e))
                return
            i = 0
            while not stop.is_set():
                t = time.perf_counter()
                try:
                    if i % 4 == 3:
                        c.plan(session, method="cem", cem={"iterations": 2, "samples": 32, "seeds_per_crop": 32},
                               admissibility=NO_SCENE_TESTS, top_k=1)
                    else:
                        c.score(session, poses)
                    stats[k]["calls"] += 1
                except Exception as e:  # the target is none
                    stats[k]["exceptions"].append(repr(e))
                stats[k]["longest_call_s"] = max(stats[k]["longest_call_s"], time.perf_counter() - t)
                i += 1
            stats[k]["reencodes"] = session.reencodes

    ctl = threading.Thread(target=controller)
    ctl.start()
    threads = [threading.Thread(target=caller, args=(k,)) for k in range(callers)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ctl.join()
    exc = [e for s in stats for e in s["exceptions"]]
    res = {"callers": callers, "kills": kills, "wall_s": round(time.monotonic() - t0, 1),
           "calls": sum(s["calls"] for s in stats), "exceptions": len(exc), "exception_examples": exc[:3],
           "reencodes_per_caller": [s["reencodes"] for s in stats],
           "longest_call_s": round(max(s["longest_call_s"] for s in stats), 2),
           "ready_after_kill_s": [o.get("ready_after_s") for o in outages]}
    res["ok"] = res["exceptions"] == 0 and all(r >= 1 for r in res["reencodes_per_caller"])
    log(f"restart: {res['calls']} calls, {res['exceptions']} exceptions, re-encodes {res['reencodes_per_caller']}, "
        f"ready after kill {res['ready_after_kill_s']} s, longest call {res['longest_call_s']} s -> "
        f"{'PASS' if res['ok'] else 'FAIL'}")
    return res


# -- (d) 20 robots ----------------------------------------------------------------------------------------
def robots(n: int = 20, duration_s: float = 90.0) -> dict[str, Any]:
    env = _env()
    log(f"robots: {n} clients x (encode, score 64, plan CEM, delete) for {duration_s:.0f} s")
    lat: dict[str, list[float]] = {"encode": [], "score": [], "plan": []}
    errors: list[str] = []
    cycles = [0]
    lock = threading.Lock()
    with serve(env, port=free_port()) as srv:
        t_end = time.monotonic() + duration_s

        def robot(k: int) -> None:
            rng = np.random.default_rng(1000 + k)
            with GraspClient(srv.url) as c:
                while time.monotonic() < t_end:
                    try:
                        cloud = box_on_table(rng, center=tuple(rng.uniform(-0.05, 0.05, 2)))
                        t = time.perf_counter()
                        s = c.encode(cloud, plane=[0, 0, 1, 0])
                        t1 = time.perf_counter()
                        c.score(s, top_down_poses(rng, 64, center=(0, 0, 0.05)))
                        t2 = time.perf_counter()
                        c.plan(s, method="cem", cem={"iterations": 3, "samples": 32, "seeds_per_crop": 64}, top_k=3)
                        t3 = time.perf_counter()
                        c.delete_session(s)
                        with lock:
                            lat["encode"].append(t1 - t)
                            lat["score"].append(t2 - t1)
                            lat["plan"].append(t3 - t2)
                            cycles[0] += 1
                            if cycles[0] % 25 == 0:
                                log(f"robots: {cycles[0]} cycles, {len(errors)} errors, "
                                    f"{t_end - time.monotonic():.0f} s left")
                    except Exception as e:  # the target is none
                        errors.append(repr(e))

        threads = [threading.Thread(target=robot, args=(k,)) for k in range(n)]
        t0 = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.monotonic() - t0
        m = httpx.get(srv.url + "/metrics").text
    res = {"robots": n, "duration_s": duration_s, "wall_s": round(wall, 1), "cycles": cycles[0],
           "requests": 4 * cycles[0], "errors": len(errors), "error_examples": errors[:3],
           "status_503_served": sum(float(x) for x in re.findall(r'^equigq_requests_total\{[^}]*status="503"[^}]*\} (\S+)$', m, re.M)),
           **{f"{k}_p50_ms": round(pct(v, 50) * 1000, 1) for k, v in lat.items()},
           **{f"{k}_p95_ms": round(pct(v, 95) * 1000, 1) for k, v in lat.items()}}
    res["ok"] = res["errors"] == 0 and res["cycles"] > 0
    log(f"robots: {res['cycles']} cycles ({res['requests']} requests), {len(errors)} errors -> "
        f"{'PASS' if res['ok'] else 'FAIL'}")
    return res


PARTS = {"churn": churn, "slowloris": slowloris, "restart": restart, "robots": robots}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", choices=[*PARTS, "all"], default="all")
    ap.add_argument("--sessions", type=int, default=5000, help="churn: sessions encoded")
    ap.add_argument("--budget-mb", type=float, default=64.0, help="churn: EQUIGQ_SESSION_BUDGET_MB")
    ap.add_argument("--conns", type=int, default=200, help="slowloris: header tricklers")
    ap.add_argument("--callers", type=int, default=4, help="restart: SDK callers")
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--duration", type=float, default=90.0, help="robots: seconds")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    parts = list(PARTS) if a.part == "all" else [a.part]
    kwargs = {"churn": {"sessions": a.sessions, "budget_mb": a.budget_mb}, "slowloris": {"conns": a.conns},
              "restart": {"callers": a.callers}, "robots": {"n": a.robots, "duration_s": a.duration}}
    summary: dict[str, Any] = {"machine": machine()}
    for p in parts:
        t0 = time.monotonic()
        summary[p] = PARTS[p](**kwargs[p])
        summary[p]["part_wall_s"] = round(time.monotonic() - t0, 1)
    write_summary(summary, a.out)
    ok = all(summary[p]["ok"] for p in parts)
    log("soak: " + ("PASS" if ok else "FAIL") + " " + ", ".join(f"{p}={'ok' if summary[p]['ok'] else 'FAIL'}" for p in parts))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
