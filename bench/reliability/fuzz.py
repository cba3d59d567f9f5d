"""Schemathesis against a live ``equigq serve``: every operation, JSON and msgpack bodies.

The server runs the shrunk test checkpoint with small limits (points, crops, body size, CEM
evaluations) so that a valid case costs milliseconds and a run of 10,000+ fits a 2-core box.
Cases come from schemathesis' own strategies (``APIOperation.as_strategy``), positive and
negative, driven by hypothesis without shrinking: a failure is recorded (status, body, curl)
and the run goes on, so the counts are complete.

msgpack bodies go through a schemathesis serializer for ``application/msgpack`` that turns
rectangular numeric lists into the wire format's ndarray maps (``<f8``/``<f4``) or leaves them
as lists, at random, so both decoding paths of ``clients/wire.py`` are exercised; msgpack
answers (``Accept: application/msgpack``) are read back by a deserializer for the response
schema check.

Checks per case: no 5xx (a 503 whose JSON code is ``overloaded`` / ``not_ready`` and that
carries ``Retry-After`` is the documented shedding answer and allowed), the response matches
its documented schema, its status code and content type are documented. A fraction of
``/score``, ``/plan`` and ``/sessions/{id}`` cases carry the id of a live session so they get
past the 404 and into validation and the worker.

    python -m bench.reliability.fuzz --cases 12000 --out bench/out/fuzz.json
"""
from __future__ import annotations

import argparse
import random
import time
from collections import Counter, defaultdict
from typing import Any

import numpy as np

from bench.reliability.common import free_port, log, machine, serve, tiny_weights, write_summary

#: Small limits: every generated cloud, crop list and plan stays cheap (EQUIGQ_MAX_POSES cannot
#: go below 10,000; hypothesis rarely builds long lists anyway).
FUZZ_ENV = {
    "EQUIGQ_WARMUP": "false",
    "EQUIGQ_MAX_POINTS": "512",
    "EQUIGQ_MAX_CROPS": "2",
    "EQUIGQ_MAX_BODY_MB": "1",
    "EQUIGQ_MAX_CEM_EVALUATIONS": "4096",
    "EQUIGQ_SESSION_BUDGET_MB": "32",
    "EQUIGQ_JOB_TIME_BUDGET_S": "30",
    "EQUIGQ_LOG_LEVEL": "warning",
}
BODY_OPS = ("encode", "score", "plan")
SESSION_OPS = ("score", "plan", "get_session", "delete_session")
ALLOWED_503 = {"overloaded", "not_ready"}


def _ndarrayish(v: list, rng: random.Random) -> Any:
    try:
        a = np.asarray(v)
    except (ValueError, OverflowError):
        return None
    if a.dtype.kind not in "fi" or a.size == 0 or a.ndim > 4:
        return None
    choice = rng.random()
    if choice < 0.4:
        return None  # stays a nested list
    dtype = "<f4" if choice < 0.7 else "<f8"
    with np.errstate(over="ignore"):
        b = np.ascontiguousarray(a.astype(dtype))
    return {"dtype": dtype, "shape": list(b.shape), "data": b.tobytes()}


def _to_wire(v: Any, rng: random.Random) -> Any:
    if isinstance(v, dict):
        return {k: _to_wire(x, rng) for k, x in v.items()}
    if isinstance(v, list):
        nd = _ndarrayish(v, rng)
        return nd if nd is not None else [_to_wire(x, rng) for x in v]
    if isinstance(v, int) and not isinstance(v, bool) and not -(2**63) <= v < 2**64:
        return float(v) if abs(v) < 1.7e308 else (float("inf") if v > 0 else float("-inf"))
    return v


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def _register_msgpack(rng: random.Random) -> None:
    import msgpack
    import schemathesis

    from clients import wire

    @schemathesis.serializer(wire.MSGPACK)
    def _pack(ctx, value):  # noqa: ANN001 - schemathesis' signature
        return msgpack.packb(_to_wire(value, rng), use_bin_type=True)

    @schemathesis.deserializer(wire.MSGPACK)
    def _unpack(ctx, response):  # noqa: ANN001
        return _plain(wire.unpack(response.content))


def _live_sessions(url: str, n: int = 4) -> list[str]:
    import httpx

    rng = np.random.default_rng(0)
    ids = []
    with httpx.Client(base_url=url, timeout=60) as c:
        for _ in range(n):
            pts = (rng.normal(size=(300, 3)) * 0.03).astype(np.float32)
            r = c.post("/encode", json={"points": pts.tolist(), "centers": [[0, 0, 0]]})
            r.raise_for_status()
            ids.append(r.json()["session_id"])
    return ids


def run(url: str, cases: int, seed: int = 0, session_share: float = 0.5) -> dict[str, Any]:
    import hypothesis
    import hypothesis.errors
    import requests
    import schemathesis
    from hypothesis import HealthCheck, Phase, given, strategies as st
    from schemathesis.specs.openapi.checks import (content_type_conformance, response_schema_conformance,
                                             status_code_conformance)
    from schemathesis import GenerationMode

    from clients import wire

    rng = random.Random(seed)
    _register_msgpack(rng)
    schema = schemathesis.openapi.from_url(url + "/openapi.json")
    ops = {}
    for result in schema.get_all_operations():
        op = result.ok()
        ops[op.definition.raw["operationId"]] = op
    # (operation, media type or None, mode) -> share of the cases; bodies carry the fuzzing
    plan: list[tuple[str, str | None, GenerationMode, int]] = []
    body_share = int(cases * 0.9 / (len(BODY_OPS) * 2 * 2))
    rest = max(20, int(cases * 0.1 / (2 * (len(ops) - len(BODY_OPS)))))
    for name in ops:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            if name in BODY_OPS:
                for media in (wire.JSON, wire.MSGPACK):
                    plan.append((name, media, mode, body_share))
            else:
                plan.append((name, None, mode, rest))

    live = _live_sessions(url)
    http = requests.Session()
    stats: dict[str, Counter] = defaultdict(Counter)
    statuses: Counter = Counter()
    fields: Counter = Counter()  # which field the 4xx answers named: how deep the cases got
    examples: dict[str, list] = defaultdict(list)
    failures: dict[tuple[str, str], dict[str, Any]] = {}
    total = {"n": 0, "5xx": 0, "500": 0, "503_allowed": 0, "schema_failures": 0, "transport_errors": 0}
    t_start = time.monotonic()
    next_report = [250]

    def record(key: tuple[str, str], case, response, message: str) -> None:
        entry = failures.setdefault(key, {"count": 0})
        entry["count"] += 1
        if entry["count"] == 1:
            entry.update(message=message[:1500], status=getattr(response, "status_code", None),
                         body=(getattr(response, "text", "") or "")[:500])
            try:
                entry["curl"] = case.as_curl_command()[:1500]
            except Exception:  # a curl line is a courtesy; a body it cannot render must not stop the run
                pass

    def handle(case, op_name: str, media: str | None, use_live: bool) -> None:
        nonlocal live
        if use_live and op_name in SESSION_OPS:
            sid = live[rng.randrange(len(live))]
            if op_name in ("score", "plan") and isinstance(case.body, dict):
                case.body["session_id"] = sid
            elif op_name in ("get_session", "delete_session"):
                case.path_parameters = {**(case.path_parameters or {}), "session_id": sid}
        headers = {"Accept": wire.MSGPACK} if media == wire.MSGPACK and rng.random() < 0.5 else None
        tag = f"{op_name}:{media or '-'}:{case.meta.generation.mode.value if case.meta else '?'}"
        try:
            response = case.call(base_url=url, session=http, headers=headers, timeout=60)
        except Exception as e:  # the server must never drop a connection on us
            total["transport_errors"] += 1
            record((tag, f"transport {type(e).__name__}"), case, None, repr(e))
            return
        total["n"] += 1
        stats[tag]["cases"] += 1
        statuses[response.status_code] += 1
        stats[tag][str(response.status_code)] += 1
        if 400 <= response.status_code < 500:
            try:
                err = response.json()
                fields[f"{op_name} {response.status_code} {err.get('field')}"] += 1
                if len(examples[op_name]) < 5 and err.get("field") not in {e[0] for e in examples[op_name]}:
                    examples[op_name].append((err.get("field"), str(err.get("detail"))[:160]))
            except Exception:  # 4xx bodies are checked by the schema check; here only tallied
                pass
        if response.status_code >= 500:
            code = None
            try:
                code = response.json().get("code")
            except Exception:  # a 5xx whose body is not our JSON is a failure either way
                pass
            if response.status_code == 503 and code in ALLOWED_503 and "retry-after" in response.headers:
                total["503_allowed"] += 1
            else:
                total["5xx"] += 1
                total["500"] += response.status_code == 500
                record((tag, f"server error {response.status_code}"), case, response, f"code={code}")
        if op_name == "delete_session" and response.status_code == 204 and use_live:
            live = [s for s in live if s != case.path_parameters["session_id"]] or _live_sessions(url, 4)
        if response.status_code in (404,) and use_live and op_name in SESSION_OPS:
            live = _live_sessions(url, 4)  # evicted under the small budget: keep a live pool
        try:
            case.validate_response(response, checks=[response_schema_conformance, status_code_conformance,
                                                     content_type_conformance])
        except (Exception, BaseExceptionGroup) as e:  # schemathesis raises a failure group naming the check
            total["schema_failures"] += 1
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            record((tag, f"check: {first[:120]}"), case, response, str(e))
        if total["n"] >= next_report[0]:
            next_report[0] += 250
            el = time.monotonic() - t_start
            log(f"{total['n']:6d} cases ({total['n'] / el:5.1f}/s)  5xx={total['5xx']} 503ok={total['503_allowed']} "
                f"schema={total['schema_failures']} transport={total['transport_errors']}  [{tag}]")

    for name, media, mode, n in plan:
        op = ops[name]
        strategy = op.as_strategy(generation_mode=mode, media_type=media) if media else op.as_strategy(generation_mode=mode)

        @hypothesis.settings(max_examples=n, database=None, deadline=None, phases=[Phase.generate],
                             suppress_health_check=list(HealthCheck), derandomize=False)
        @hypothesis.seed(seed)
        @given(case=strategy, use_live=st.floats(0, 1).map(lambda x: x < session_share))
        def _one(case, use_live):
            handle(case, name, media, use_live)

        before = total["n"]
        t0 = time.monotonic()
        try:
            _one()
        except hypothesis.errors.Unsatisfiable:
            pass  # e.g. no negative case exists for a parameterless GET: nothing to send
        log(f"{name} {media or '(no body)'} {mode.value}: {total['n'] - before} cases in {time.monotonic() - t0:.1f} s")

    elapsed = time.monotonic() - t_start
    by_media = Counter()
    for tag, c in stats.items():
        by_media[tag.split(":")[1]] += c["cases"]
    return {
        "cases": total["n"], "by_body_type": dict(by_media), "server_errors_5xx": total["5xx"],
        "status_500": total["500"], "allowed_503": total["503_allowed"], "schema_failures": total["schema_failures"],
        "transport_errors": total["transport_errors"], "statuses": {str(k): v for k, v in sorted(statuses.items())},
        "per_operation": {k: dict(v) for k, v in sorted(stats.items())},
        "rejected_fields": dict(fields.most_common()), "reject_examples": dict(examples), "elapsed_s": round(elapsed, 1),
        "failures": [{"where": k[0], "what": k[1], **v} for k, v in failures.items()],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=12_000, help="cases to aim for over all operations (default 12000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--url", default=None, help="fuzz a running server instead of starting one")
    ap.add_argument("--out", default=None, help="JSON summary path")
    a = ap.parse_args(argv)
    t0 = time.monotonic()
    if a.url:
        result = run(a.url.rstrip("/"), a.cases, a.seed)
    else:
        env = {**FUZZ_ENV, "EQUIGQ_WEIGHTS": str(tiny_weights())}
        log(f"starting equigq serve with {env}")
        with serve(env, port=free_port()) as srv:
            result = run(srv.url, a.cases, a.seed)
            tracebacks = srv.output().count("Traceback")
        result["server_log_tracebacks"] = tracebacks
        result["server_env"] = env
    result["wall_s"] = round(time.monotonic() - t0, 1)
    write_summary({"machine": machine(), **result}, a.out)
    ok = result["server_errors_5xx"] == 0 and result["transport_errors"] == 0 and result["schema_failures"] == 0
    log("fuzz: " + ("PASS" if ok else "FAIL") + f" ({result['cases']} cases, {result['server_errors_5xx']} 5xx)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
