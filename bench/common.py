"""Shared benchmark helpers: machine description, timing with percentiles, GEMM peak."""
from __future__ import annotations

import os
import platform
import time
from datetime import date
from typing import Callable

import numpy as np

__all__ = ["machine", "timeit", "gemm_peak", "markdown_table"]


def machine() -> dict:
    import torch

    cpu = platform.processor() or "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "date": date.today().isoformat(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }


def timeit(fn: Callable[[], object], repeats: int = 5, warmup: int = 1, budget_s: float | None = None) -> dict:
    """Wall-clock seconds of ``fn``: p50, p95, min over ``repeats`` runs after ``warmup`` runs.
    ``budget_s`` stops early (at least one timed run) so slow paths do not take forever."""
    for _ in range(warmup):
        fn()
    times: list[float] = []
    start = time.perf_counter()
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if budget_s is not None and time.perf_counter() - start > budget_s:
            break
    a = np.asarray(times)
    return {"p50": float(np.median(a)), "p95": float(np.percentile(a, 95)), "min": float(a.min()), "n": len(a)}


def gemm_peak(dtype: str = "bf16", repeats: int = 5) -> dict:
    """This machine's measured GEMM throughput, GFLOP/s: the best of square GEMMs (1024-4096) and
    of GEMMs shaped like the MAF projection ((8 x 1024) x 256 @ 256 x 512, which stays in cache and
    beats large square GEMMs on this CPU). ``peak`` is the best of all; every shape is reported."""
    import torch

    dt = {"bf16": torch.bfloat16, "fp32": torch.float32}[dtype]
    shapes = {f"square {n}": (n, n, n) for n in (1024, 2048, 4096)}
    shapes.update({"projection-shaped 8192x256x512": (8192, 256, 512), "projection-shaped 4096x256x512": (4096, 256, 512)})
    out = {}
    for name, (m, k, n) in shapes.items():
        a, b = torch.randn(m, k, dtype=dt), torch.randn(k, n, dtype=dt)
        t = timeit(lambda: a @ b, repeats=repeats, warmup=2)["min"]
        out[name] = 2 * m * k * n / t / 1e9
    out["peak"] = max(out.values())
    return out


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        out.append("| " + " | ".join(str(r.get(c, "")) for c in columns) + " |")
    return "\n".join(out)
