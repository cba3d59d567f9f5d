"""Smoke check of the compose stack (docker/README.md): an SDK session encoded through replica A,
scored and planned through replica B, read through the proxy, then re-encoded by the SDK after a
Redis restart. From the repository root, with the stack up on the ports below:

    PYTHONPATH=. .venv/bin/python docker/smoke.py
"""
import os
import time
import httpx
import numpy as np
from clients import GraspClient
from tests.service.helpers import box_on_table, top_down_poses

A = f"http://127.0.0.1:{os.environ.get('REPLICA_A_PORT', 8001)}"
B = f"http://127.0.0.1:{os.environ.get('REPLICA_B_PORT', 8002)}"
PROXY = f"http://127.0.0.1:{os.environ.get('HOST_PORT', 8000)}"
pts = box_on_table(np.random.default_rng(0))
poses = top_down_poses(np.random.default_rng(1), 64, center=(0.0, 0.0, 0.05))
with GraspClient(A) as a, GraspClient(B) as b:
    t = time.perf_counter()
    s = a.encode(pts, plane=[0, 0, 1, 0])
    print(f"A encode: session {s.session_id}, crops {s.n_crops} ({s.crop_source}), {1e3 * (time.perf_counter() - t):.0f} ms")
    sa, sb = a.score(s, poses), b.score(s, poses)
    print(f"score 64 poses on A and on B: identical={np.array_equal(sa.score, sb.score)}, "
          f"best {sa.score.max():.4f} at {int(sa.score.argmax())}")
    t = time.perf_counter()
    p = b.plan(s, method="cem", cem={"iterations": 3, "samples": 32, "seeds_per_crop": 64}, seed=0)
    g = p.best
    print(f"B plan (cem 3x32, 64 seeds): {len(p.grasps)} grasps, evaluations {p.evaluations}, "
          f"{1e3 * (time.perf_counter() - t):.0f} ms")
    print(f"  best position {np.round(g.position, 4).tolist()} quaternion {np.round(g.quaternion, 4).tolist()} "
          f"score {g.score:.4f}, reencodes {s.reencodes}")
    info_a, info_b = a.get_session(s), b.get_session(s)
    print(f"GET /sessions on A and B: same crop centres="
          f"{all(np.array_equal(x.center, y.center) for x, y in zip(info_a.crops, info_b.crops))}, "
          f"{len(info_a.crops)} crop(s)")
served = []
with httpx.Client(base_url=PROXY) as c:
    for _ in range(4):
        r = c.get(f"/sessions/{s.session_id}")
        served.append((r.status_code, r.headers.get("x-served-by")))
print("via the proxy, GET /sessions x4:", served)

# the Redis restarts (no persistence): the SDK re-encodes through the proxy from the cloud it kept
import subprocess
subprocess.run(f"docker-compose -f docker/compose.yaml -p {os.environ.get('COMPOSE_PROJECT_NAME', 'docker')} restart redis", shell=True, check=True,
               capture_output=True)
with GraspClient(PROXY) as c:
    again = c.score(s, poses)
    print(f"after a Redis restart, score through the proxy: reencodes {s.reencodes}, "
          f"same scores={np.allclose(again.score, sa.score, rtol=1e-5, atol=1e-6)}, new session {s.session_id}")
