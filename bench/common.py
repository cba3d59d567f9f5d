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


def gemm_peak(dtype: str = "bf16", n: int = 2048, repeats: int = 5) -> float:
    """Measured dense square GEMM throughput on this machine, GFLOP/s (best of ``repeats``)."""
    import torch

    dt = {"bf16": torch.bfloat16, "fp32": torch.float32}[dtype]
    a, b = torch.randn(n, n, dtype=dt), torch.randn(n, n, dtype=dt)
    t = timeit(lambda: a @ b, repeats=repeats, warmup=2)["min"]
    return 2 * n**3 / t / 1e9


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        out.append("| " + " | ".join(str(r.get(c, "")) for c in columns) + " |")
    return "\n".join(out)
