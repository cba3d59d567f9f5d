"""The hand-made bad-body battery against a live ``equigq serve``: every body must get a 4xx in
the service's JSON error format (``{"code", "detail", "field"}``), naming the field where there
is one, and the server must go on answering (checked after every body).

Bodies: wrong types, NaN/inf, numbers beyond float range, astronomic coordinates, wrong shapes,
ragged and deep nesting, zero quaternions and non-rotations, out-of-range options, unknown
fields, in JSON and in msgpack (nested lists and ndarray maps); malformed bodies (empty, not an
object, truncated or garbage JSON/msgpack, invalid UTF-8, malformed ndarray maps); and HTTP-level
faults sent over a raw socket (bad or missing Content-Type, Content-Length ``abc`` / ``-5`` /
over the limit / longer than the body, an oversized chunked body, a malformed request line).

    python -m bench.reliability.battery --out bench/out/battery.json
"""
from __future__ import annotations

import argparse
import json
import socket
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import httpx
import msgpack
import numpy as np

from bench.reliability.common import free_port, log, machine, serve, tiny_weights, write_summary
from bench.reliability.fuzz import FUZZ_ENV
from clients import wire

BODY_TIMEOUT_S = 2.0  # so that a Content-Length longer than its body is answered within the run
HUGE = "1" + "0" * 400
I4 = np.eye(4).tolist()


@dataclass
class Bad:
    name: str
    path: str
    body: bytes
    ctype: str | None = "application/json"
    field: str | None = None  # the field the error must name (its top-level part)
    status: tuple[int, ...] = ()  # () = any 4xx
    raw: bytes | None = None  # a whole HTTP request sent over a socket instead


def _j(obj: Any) -> bytes:
    return json.dumps(obj).encode()


def _m(obj: Any) -> bytes:
    return wire.pack(obj)


def _nd(a: Any, dtype: str = "<f4", shape: Any = None, data: Any = None) -> dict[str, Any]:
    arr = np.asarray(a, dtype=np.dtype(dtype) if dtype in ("<f4", "<f8", "<i4", "<i8") else np.float32)
    return {"dtype": dtype, "shape": list(arr.shape) if shape is None else shape,
            "data": arr.tobytes() if data is None else data}


def _deep(depth: int) -> Any:
    d: Any = 0.0
    for _ in range(depth):
        d = [d]
    return d


def bodies(session_id: str, cloud: list) -> list[Bad]:
    out: list[Bad] = []
    pts = cloud[:60]
    # -- field values that must be refused by name, sent in JSON and in msgpack ----------------------
    enc_values: dict[str, list[tuple[str, Any]]] = {
        "points": [("string", "abc"), ("bool", True), ("object", {"x": 1}), ("empty", []), ("rows of 2", [[0, 0]] * 5),
                   ("rows of 4", [[0, 0, 0, 0]] * 5), ("3-d", [[[0, 0, 0]]]), ("ragged", [[0, 0, 0], [0, 0]]),
                   ("strings inside", [["0", "0", "0"]]), ("null inside", [[0, None, 0]]),
                   ("NaN", [[0, 0, 0], [float("nan"), 0, 0]]), ("inf", [[0, 0, float("inf")]]),
                   ("-inf", [[float("-inf"), 0, 0]]), ("astronomic", [[0, 0, 0], [3e38, 0, 0]]),
                   ("1 km + 1 m", [[1001.0, 0, 0]]), ("over max_points", [[0, 0, 0]] * 600),
                   ("deep nesting", _deep(200)), ("scalar", 5)],
        "labels": [("wrong length", [0, 1]), ("floats", [0.5] * 60), ("strings", ["a"] * 60), ("2-d", [[0]] * 60),
                   ("NaN", [float("nan")] * 60)],
        "centers": [("rows of 2", [[0, 0]]), ("NaN", [[float("nan"), 0, 0]]), ("too many", [[0, 0, 0]] * 5),
                    ("astronomic", [[0, 0, 2e6]]), ("string", "c")],
        "plane": [("3 numbers", [0, 0, 1]), ("zero normal", [0, 0, 0, 0]), ("NaN", [0, 0, 1, float("nan")]),
                  ("downward normal", [0, 0, -1, 0]), ("offset 50 km", [0, 0, 1, -5e4]), ("string", "table")],
        "up": [("zero", [0, 0, 0]), ("2 numbers", [0, 1]), ("inf", [0, 0, float("inf")]), ("string", "z")],
        "crop_radius": [("negative", -0.1), ("zero", 0), ("string", "big"), ("over 1 m", 5.0), ("not r_c", 0.5)],
        "max_crops": [("zero", 0), ("over limit", 99), ("float", 1.5), ("string", "x")],
        "bogus_field": [("unknown field", 1)],
    }
    for fname, values in enc_values.items():
        for label, v in values:
            obj = {"points": pts, fname: v} if fname != "points" else {"points": v}
            want = fname if fname != "bogus_field" else "bogus_field"
            out.append(Bad(f"/encode {fname} {label} (JSON)", "/encode", _j(obj), field=want, status=(422,)))
            out.append(Bad(f"/encode {fname} {label} (msgpack)", "/encode", _m(obj), wire.MSGPACK, field=want,
                           status=(422,)))
    R_bad = [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    mirror = [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    score_values: dict[str, list[tuple[str, dict]]] = {
        "poses": [("3x3", {"poses": [np.eye(3).tolist()]}), ("not a rotation", {"poses": [R_bad]}),
                  ("mirror (det -1)", {"poses": [mirror]}), ("NaN", {"poses": [[[float("nan")] * 4] * 4]}),
                  ("translation 100 km", {"poses": [[[1, 0, 0, 1e5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]]}),
                  ("empty", {"poses": []}), ("string", {"poses": "eye"}), ("flat 16", {"poses": [list(range(16))]}),
                  ("with positions too", {"poses": [I4], "positions": [[0, 0, 0]], "quaternions": [[0, 0, 0, 1]]})],
        "positions": [("without quaternions", {"positions": [[0, 0, 0]]}), ("rows of 2", {"positions": [[0, 0]], "quaternions": [[0, 0, 0, 1]]}),
                      ("inf", {"positions": [[float("inf"), 0, 0]], "quaternions": [[0, 0, 0, 1]]})],
        "quaternions": [("zero", {"positions": [[0, 0, 0]], "quaternions": [[0, 0, 0, 0]]}),
                        ("rows of 3", {"positions": [[0, 0, 0]], "quaternions": [[0, 0, 1]]}),
                        ("count mismatch", {"positions": [[0, 0, 0]] * 2, "quaternions": [[0, 0, 0, 1]]}),
                        ("NaN", {"positions": [[0, 0, 0]], "quaternions": [[float("nan"), 0, 0, 1]]})],
        "crop": [("negative", {"poses": [I4], "crop": -1}), ("out of range", {"poses": [I4], "crop": 99}),
                 ("float", {"poses": [I4], "crop": 1.5}), ("string", {"poses": [I4], "crop": "a"}),
                 ("bool", {"poses": [I4], "crop": True}), ("wrong length", {"poses": [I4], "crop": [0, 0, 0]})],
        "admissibility": [("string", {"poses": [I4], "admissibility": "on"}),
                          ("unknown option", {"poses": [I4], "admissibility": {"gravity": False}}),
                          ("negative clearance", {"poses": [I4], "admissibility": {"clearance_m": -1}}),
                          ("table not bool", {"poses": [I4], "admissibility": {"table": "maybe"}})],
        "session_id": [("unknown", {"poses": [I4], "session_id": "no-such-session"}),
                       ("number", {"poses": [I4], "session_id": 12})],
    }
    for fname, values in score_values.items():
        for label, extra in values:
            obj = {"session_id": session_id, **extra}
            status = (404,) if label == "unknown" else (422,)
            named = "quaternions" if label == "without quaternions" else fname  # the missing one is named
            for form, ct, enc in (("JSON", "application/json", _j), ("msgpack", wire.MSGPACK, _m)):
                out.append(Bad(f"/score {fname} {label} ({form})", "/score", enc(obj), ct, field=named, status=status))
    plan_values: list[tuple[str, str, dict]] = [
        ("method", "unknown", {"method": "sgd"}), ("cem", "negative iterations", {"cem": {"iterations": -1}}),
        ("cem", "over the evaluation limit", {"cem": {"iterations": 1000, "samples": 4096}}),
        ("cem", "elite_frac 2", {"cem": {"elite_frac": 2.0}}), ("cem", "unknown key", {"cem": {"temperature": 1}}),
        ("top_k", "negative", {"top_k": -1}), ("sampler", "unknown", {"sampler": "random"}),
        ("max_approach_deg", "1000 deg", {"max_approach_deg": 1000}), ("seed", "string", {"seed": "x"}),
        ("candidates", "not rotations", {"method": "rank", "candidates": [R_bad]}),
        ("candidate_quaternions", "zero", {"method": "rank", "candidate_positions": [[0, 0, 0]],
                                           "candidate_quaternions": [[0, 0, 0, 0]]}),
        ("points", "session and points", {"points": pts}),
    ]
    for fname, label, extra in plan_values:
        obj = {"session_id": session_id, **extra}
        for form, ct, enc in (("JSON", "application/json", _j), ("msgpack", wire.MSGPACK, _m)):
            out.append(Bad(f"/plan {fname} {label} ({form})", "/plan", enc(obj), ct,
                           field=fname if fname != "points" else None, status=(422,)))
    # -- ndarray maps (msgpack only) ---------------------------------------------------------------
    good = np.asarray(pts, np.float32)
    for label, nd in [("complex dtype", _nd(good, "<c8", data=good.tobytes())),
                      ("object dtype", {"dtype": "|O", "shape": [60, 3], "data": good.tobytes()}),
                      ("dtype not a string", {"dtype": 4, "shape": [60, 3], "data": good.tobytes()}),
                      ("negative shape", _nd(good, shape=[-60, 3])), ("shape of floats", _nd(good, shape=[60.0, 3.0])),
                      ("5 dimensions", _nd(good, shape=[60, 3, 1, 1, 1])), ("short data", _nd(good, data=good.tobytes()[:-4])),
                      ("long data", _nd(good, data=good.tobytes() + b"\0" * 4)), ("data as list", _nd(good, data=[1, 2, 3])),
                      ("shape overflows int64", _nd(good, shape=[2**32, 2**32, 3], data=b"")),
                      ("shape beyond uint64", {"dtype": "<f4", "shape": [2**64 - 1, 2], "data": b""}),
                      ("big-endian NaN", _nd(np.full((4, 3), np.nan, ">f4"), "<f4", data=np.full((4, 3), np.nan, "<f4").tobytes())),
                      ("int dtype 1e18 coords", _nd(np.full((4, 3), 10**18, np.int64), "<i8"))]:
        out.append(Bad(f"/encode points ndarray {label} (msgpack)", "/encode", msgpack.packb({"points": nd}, use_bin_type=True),
                       wire.MSGPACK, field="points", status=(422,)))
    # -- whole-body faults -------------------------------------------------------------------------
    valid_j, valid_m = _j({"points": pts}), _m({"points": np.asarray(pts, np.float32)})
    for label, body, ct in [
        ("empty JSON", b"", "application/json"), ("JSON null", b"null", "application/json"),
        ("JSON list", b"[]", "application/json"), ("JSON number", b"123", "application/json"),
        ("JSON string", b'"points"', "application/json"), ("truncated JSON", valid_j[: len(valid_j) // 2], "application/json"),
        ("trailing garbage", valid_j + b"}}", "application/json"), ("invalid UTF-8", b'{"points": "\xff\xfe"}', "application/json"),
        ("NaN literal only", b"NaN", "application/json"), ("huge integer", f'{{"points": [[{HUGE}, 0, 0]]}}'.encode(), "application/json"),
        ("JSON nested 100k deep", b'{"points": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "application/json"),
        ("JSON 1e999", b'{"points": [[1e999, 0, 0]]}', "application/json"),
        ("msgpack empty", b"", wire.MSGPACK), ("msgpack nil", msgpack.packb(None), wire.MSGPACK),
        ("msgpack list", msgpack.packb([1, 2]), wire.MSGPACK), ("msgpack garbage", b"\xc1\xc1\xc1\xc1", wire.MSGPACK),
        ("msgpack int keys", msgpack.packb({1: 2}), wire.MSGPACK),
        ("msgpack ext type", msgpack.packb({"points": msgpack.ExtType(5, b"xx")}), wire.MSGPACK),
        ("msgpack nested 1000 deep", msgpack.packb({"points": _deep(1000)}), wire.MSGPACK),
        ("msgpack trailing bytes", valid_m + b"\x00", wire.MSGPACK),
        ("JSON sent as msgpack", valid_j, wire.MSGPACK), ("msgpack sent as JSON", valid_m, "application/json"),
    ]:
        # a fault inside one field is named by that field; a body that cannot be read at all is "body"
        named = "points" if label in ("huge integer", "JSON 1e999", "msgpack ext type", "msgpack nested 1000 deep") else "body"
        out.append(Bad(f"/encode {label}", "/encode", body, ct, field=named, status=(422,)))
    for cut in (1, 2, 5, 17, len(valid_m) // 3, len(valid_m) // 2, len(valid_m) - 1):
        out.append(Bad(f"/encode msgpack truncated at {cut}/{len(valid_m)}", "/encode", valid_m[:cut], wire.MSGPACK,
                       field="body", status=(422,)))
    for ct in ("text/plain", "application/xml", "multipart/form-data; boundary=x", "image/png"):
        out.append(Bad(f"/encode Content-Type {ct}", "/encode", valid_j, ct, field="body", status=(415,)))
    out.append(Bad("/encode over the 1 MB body limit", "/encode", _j({"points": [[0.123456789] * 3] * 40_000}),
                   field="body", status=(413,)))
    # -- HTTP-level faults over a raw socket -------------------------------------------------------
    def req(head: str, body: bytes = b"") -> bytes:
        return head.replace("\n", "\r\n").encode() + b"\r\n" + body

    raw_cases = [
        ("Content-Length abc", req("POST /encode HTTP/1.1\nHost: x\nContent-Type: application/json\nContent-Length: abc\n"), "Content-Length", (400,)),
        ("Content-Length -5", req("POST /encode HTTP/1.1\nHost: x\nContent-Type: application/json\nContent-Length: -5\n"), "Content-Length", (400,)),
        ("Content-Length 1e3", req("POST /encode HTTP/1.1\nHost: x\nContent-Type: application/json\nContent-Length: 1e3\n"), "Content-Length", (400,)),
        ("Content-Length 10 GB", req("POST /encode HTTP/1.1\nHost: x\nContent-Type: application/json\nContent-Length: 10000000000\n", b"{}"), "body", (413,)),
        ("Content-Length longer than the body", req("POST /encode HTTP/1.1\nHost: x\nContent-Type: application/json\nContent-Length: 500\n", b'{"points": [[0,'), "body", (408,)),
        ("two Content-Lengths", req("POST /encode HTTP/1.1\nHost: x\nContent-Type: application/json\nContent-Length: 2\nContent-Length: 3\n", b"{}"), None, (400,)),
        ("chunked over 1 MB", req("POST /encode HTTP/1.1\nHost: x\nContent-Type: application/json\nTransfer-Encoding: chunked\n",
                                   b"".join(b"%x\r\n" % 65536 + b"[" * 65536 + b"\r\n" for _ in range(20)) + b"0\r\n\r\n"), "body", (413,)),
        ("bad chunk size", req("POST /encode HTTP/1.1\nHost: x\nContent-Type: application/json\nTransfer-Encoding: chunked\n", b"zz\r\n{}\r\n0\r\n\r\n"), None, (400,)),
        ("malformed request line", b"GARBAGE\r\n\r\n", None, (400,)),
        ("no Host (HTTP/1.1)", b"POST /encode HTTP/1.1\r\nContent-Type: application/json\r\nContent-Length: 2\r\n\r\n{}", None, (400,)),
        ("header without colon", b"POST /encode HTTP/1.1\r\nHost: x\r\nbroken header\r\nContent-Length: 2\r\n\r\n{}", None, (400,)),
        ("no Content-Type", req("POST /encode HTTP/1.1\nHost: x\nContent-Length: 2\n", b"{}"), "points", (422,)),
    ]
    for label, raw, fname, status in raw_cases:
        out.append(Bad(f"HTTP {label}", "/encode", b"", None, field=fname, status=status, raw=raw))
    out.append(Bad("unknown path", "/nope", _j({}), field=None, status=(404,)))
    out.append(Bad("GET on a POST route", "/score", b"", None, field=None, status=(405,)))
    return out


def _raw(url: str, raw: bytes, wait_s: float) -> tuple[int, dict[str, str], bytes]:
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=wait_s) as s:
        try:
            s.sendall(raw)
        except OSError:
            pass  # the server may answer (413) and close before the whole body is sent
        data = b""
        while True:
            try:
                chunk = s.recv(65536)
            except (socket.timeout, TimeoutError, ConnectionResetError):
                break
            if not chunk:
                break
            data += chunk
            if b"\r\n\r\n" in data:
                head, rest = data.split(b"\r\n\r\n", 1)
                n = [int(line.split(b":")[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length:")]
                if n and len(rest) >= n[0]:
                    break
    if not data:
        return 0, {}, b""
    head, body = data.split(b"\r\n\r\n", 1)
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:] if ":" in line)}
    return int(lines[0].split()[1]), headers, body


def run(url: str) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    cloud = (rng.normal(size=(300, 3)) * 0.03).astype(np.float32)
    with httpx.Client(base_url=url, timeout=60) as c:
        r = c.post("/encode", json={"points": cloud.tolist(), "centers": [[0, 0, 0], [0.02, 0, 0]]})
        r.raise_for_status()
        sid = r.json()["session_id"]
        cases = bodies(sid, cloud.tolist())
        log(f"{len(cases)} bad bodies")
        results, failures, statuses = [], [], Counter()
        for i, b in enumerate(cases):
            t0 = time.perf_counter()
            if b.raw is not None:
                status, headers, body = _raw(url, b.raw, BODY_TIMEOUT_S + 5)
            else:
                headers_out = {"Content-Type": b.ctype} if b.ctype else {}
                method = "GET" if b.name.startswith("GET") else "POST"
                resp = c.request(method, b.path, content=b.body if method == "POST" else None, headers=headers_out)
                status, headers, body = resp.status_code, {k.lower(): v for k, v in resp.headers.items()}, resp.content
            ms = (time.perf_counter() - t0) * 1000
            problems = []
            err: dict = {}
            try:
                err = json.loads(body)
                if not isinstance(err, dict) or not {"code", "detail", "field"} <= err.keys():
                    problems.append(f"not the service's error format: {body[:200]!r}")
                    err = err if isinstance(err, dict) else {}
            except ValueError:
                problems.append(f"body is not JSON: {body[:200]!r}")
            if not 400 <= status < 500:
                problems.append(f"status {status}")
            elif b.status and status not in b.status:
                problems.append(f"status {status}, expected {b.status}")
            if "json" not in headers.get("content-type", ""):
                problems.append(f"content-type {headers.get('content-type')!r}")
            got = str(err.get("field") or "")
            top = got.split(".", 1)[0].split("[", 1)[0]
            if b.field is not None and top != b.field:
                problems.append(f"field {got!r}, expected {b.field!r}")
            alive = httpx.get(url + "/health", timeout=5).status_code == 200
            if not alive:
                problems.append("server stopped answering /health")
            statuses[status] += 1
            row = {"name": b.name, "status": status, "code": err.get("code"), "field": err.get("field"), "ms": round(ms, 1)}
            results.append(row)
            if problems:
                failures.append({**row, "problems": problems, "detail": str(err.get("detail"))[:300]})
                log(f"FAIL {b.name}: {problems} {str(err.get('detail'))[:160]}")
            if (i + 1) % 50 == 0:
                log(f"{i + 1}/{len(cases)} bodies, {len(failures)} failures")
    n_field = sum(1 for b in cases if b.field is not None)
    return {"bodies": len(cases), "json_error_4xx": len(cases) - len(failures), "failures": failures,
            "statuses": {str(k): v for k, v in sorted(statuses.items())}, "bodies_with_named_field": n_field,
            "status_5xx": sum(v for k, v in statuses.items() if k >= 500), "results": results}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default=None, help="a running server (its limits must match FUZZ_ENV)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    t0 = time.monotonic()
    env = {**FUZZ_ENV, "EQUIGQ_WEIGHTS": str(tiny_weights()), "EQUIGQ_BODY_TIMEOUT_S": str(BODY_TIMEOUT_S)}
    if a.url:
        result = run(a.url.rstrip("/"))
    else:
        with serve(env, port=free_port()) as srv:
            result = run(srv.url)
            result["server_log_tracebacks"] = srv.output().count("Traceback")
    result["wall_s"] = round(time.monotonic() - t0, 1)
    write_summary({"machine": machine(), **{k: v for k, v in result.items() if k != "results"}}, None)
    if a.out:
        write_summary({"machine": machine(), **result}, a.out)
    ok = not result["failures"] and result["bodies"] >= 100
    log(f"battery: {'PASS' if ok else 'FAIL'} ({result['json_error_4xx']}/{result['bodies']} bodies a 4xx JSON error)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
