"""Full-frame latency (issue 16 item 5): a 640x480 depth frame in, the best grasp out, through the SDK.

Renders one simulated scene (the default RealSense-class camera, ``sim.world.CameraSpec()``),
starts ``equigq serve`` on a free loopback port (the real uvicorn stack, shipped weights unless
``--weights``), and times ``GraspClient.plan_depth(depth, K, T_world_camera, mask=..., workspace=...)``
with the paper's CEM budget, float32 metres and uint16 millimetres alternating round by round.
Reports client wall time and the server's own phases (body decode + back-projection, crop finding,
scene, encode, planner). Optionally saves the session viewer's page as a screenshot (``--screenshot``,
needs chromium).

    python -m bench.depth_frame --repeats 3 --out bench/out/depth_frame.json --screenshot service/viewer.png
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import machine
from bench.service import _free_port, _pct, _start_server

#: the scene: cubes, a duck, a mug and a lego brick resting apart on the table (no physics)
OBJECTS = (("cube_small", (0.0, 0.0, 0.025)), ("cube_small", (0.09, 0.05, 0.025)), ("duck", (-0.08, -0.06, 0.03)),
           ("lego", (0.07, -0.08, 0.02)), ("mug", (-0.07, 0.08, 0.03)))


def render_frame(width: int = 640, height: int = 480) -> dict[str, np.ndarray]:
    from sim.scene import ObjectSpec, SceneSpec, build_scene
    from sim.world import CameraSpec

    objs = tuple(ObjectSpec(o, 1.0, p, (0.0, 0.0, 0.0, 1.0)) for o, p in OBJECTS)
    cam = CameraSpec(distance=0.8, tilt=np.radians(25.0), azimuth=0.7, width=width, height=height)
    scene = build_scene(SceneSpec(seed=0, object_set="pybullet", objects=objs, camera=cam))
    try:
        data = scene.render()
        mask = np.zeros(data.segmentation.shape, np.int32)
        for i, b in enumerate(scene.bodies):
            mask[data.segmentation == b.uid] = i + 1
    finally:
        scene.world.close()
    return {"depth": data.depth, "K": data.K, "T": data.T_world_camera, "mask": mask, "points": len(data.points),
            "workspace": np.asarray(cam.workspace)}


def main(repeats: int = 3, warmup: int = 1, weights: str | None = None, out: str | None = None,
         screenshot: str | None = None, torch_threads: int | None = None) -> dict[str, Any]:
    from clients import GraspClient

    frame = render_frame()
    mm = np.round(frame["depth"] * 1000.0).astype(np.uint16)
    port = _free_port()
    env = {"EQUIGQ_LOG_LEVEL": "warning"}
    if weights:
        env["EQUIGQ_WEIGHTS"] = weights
    if torch_threads:
        env["EQUIGQ_TORCH_THREADS"] = str(torch_threads)
    log = Path(os.environ.get("TMPDIR", "/tmp")) / f"bench-depth-{port}.log"
    proc = _start_server("127.0.0.1", port, env, log)
    url = f"http://127.0.0.1:{port}"
    walls: dict[str, list[float]] = {"float32_m": [], "uint16_mm": []}
    phases: dict[str, list[dict]] = {"float32_m": [], "uint16_mm": []}
    result: dict[str, Any] = {"machine": machine(), "frame": {"width": 640, "height": 480,
                              "points_in_workspace": frame["points"]}, "command": "python -m bench.depth_frame "
                              f"--repeats {repeats}" + (f" --weights {weights}" if weights else "")}
    try:
        with GraspClient(url) as c:
            result["weights_id"] = c.info().weights_id
            for r in range(warmup + repeats):
                for name, depth, scale in (("float32_m", frame["depth"], None), ("uint16_mm", mm, 0.001)):
                    t0 = time.perf_counter()
                    plan = c.plan_depth(depth, frame["K"], frame["T"], mask=frame["mask"], depth_scale=scale,
                                        workspace=frame["workspace"], top_k=1)
                    wall = 1e3 * (time.perf_counter() - t0)
                    assert plan.best is not None, plan.reason
                    if r >= warmup:
                        walls[name].append(wall)
                        phases[name].append(dict(plan.timings))
                    last = plan
                    if r < warmup + repeats - 1 or name != "uint16_mm" or not screenshot:
                        c.delete_session(plan.session)
                print(f"round {r + 1}/{warmup + repeats}{' (warm-up)' if r < warmup else ''}: "
                      f"{walls['float32_m'][-1] if r >= warmup else wall:.0f} ms", flush=True)
            result["crops"] = len(last.session.crops)
            result["best_score"] = last.best.score
            if screenshot:
                view = c.view_url(last.session)
                chrome = shutil.which("chromium") or shutil.which("chromium-browser")
                subprocess.run([chrome, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                                "--window-size=900,640", "--virtual-time-budget=5000", f"--screenshot={screenshot}",
                                view + "&size=900x640"], check=True, capture_output=True, timeout=120)
    finally:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
    result["modes"] = {}
    for name in walls:
        st = _pct(walls[name])
        for k in ("parse_ms", "crops_ms", "scene_ms", "encode_ms", "planner_total_ms", "total_ms"):
            vals = [p.get(k) for p in phases[name] if p.get(k) is not None]
            if vals:
                st[f"server_{k}_p50"] = float(np.percentile(vals, 50))
        result["modes"][name] = st
    print(json.dumps(result, indent=1))
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--screenshot", default=None)
    a = ap.parse_args()
    main(a.repeats, a.warmup, a.weights, a.out, a.screenshot, a.threads)
