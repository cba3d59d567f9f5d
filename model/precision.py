"""bf16 scoring on a CPU: does this CPU do bf16 natively, how fast is bf16 for a loaded model on
the calling thread, and how far do its scores move from fp32's.

The service's ``EQUIGQ_PRECISION=auto`` decides with these (``service/precision.py``); the same
functions answer the question offline for a checkpoint. They compare scores on one fixed,
seeded synthetic batch: a screening number, not the validation metrics or the cell's GSR.
"""
from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

__all__ = ["native_bf16", "with_precision", "probe_batch", "time_precisions", "bf16_agreement", "recorded_check",
           "CHECKS"]

#: poses of the probe batch: one CEM iteration's samples for shared-encoding models. Re-encoding
#: models run a full network pass per pose (up to 12 ms each on a CPU): a quarter of that keeps
#: the probe to a few seconds; at 8 poses the light PointNetGPD's bf16 gain did not show (1.05x
#: against 2.1x at 64, measured here), so fewer would misjudge it
SHARED_POSES = 128
REENCODE_POSES = 32
#: where the kernel lists the CPU's features
CPUINFO = Path("/proc/cpuinfo")
#: per weights id, the offline comparison of bf16 against fp32 on validation and in the cell:
#: {weights_id: {"bf16": "ok" | "worse", "val": {...}, "cell": {...}, "command": ..., "date": ...}}
CHECKS = Path(__file__).resolve().parent / "weights" / "precision_checks.json"


def _cpuinfo_flags() -> set[str]:
    try:
        text = CPUINFO.read_text(errors="replace")
    except OSError:
        return set()
    for line in text.splitlines():
        key = line.split(":", 1)[0].strip().lower()
        if key in ("flags", "features"):  # x86: flags; aarch64: Features
            return set(line.split(":", 1)[1].split())
    return set()


def native_bf16() -> tuple[bool, str]:
    """(whether this CPU has bf16 arithmetic in hardware, how that was found out).

    torch's own CPU capability queries first (``torch.cpu._is_avx512_bf16_supported`` /
    ``_is_amx_tile_supported``: private, hence looked up, not assumed); where this torch has
    none or they say no, the kernel's CPU flags (x86 ``avx512_bf16`` / ``amx_bf16``, aarch64 ``bf16``).
    Without native support bf16 is emulated and slower than fp32."""
    import torch

    cpu = getattr(torch, "cpu", None)
    said = []
    for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        fn = getattr(cpu, name, None)
        if callable(fn):
            try:
                ok = bool(fn())
            except Exception:  # a probe this build cannot answer counts as "no"
                ok = False
            said.append(f"torch.cpu.{name}()={ok}")
            if ok:
                return True, ", ".join(said)
    # torch has no query, or said no: the flags can still name an extension its queries do not
    # cover (aarch64 bf16)
    hits = sorted(_cpuinfo_flags() & {"avx512_bf16", "amx_bf16", "bf16"})
    said.append("/proc/cpuinfo flags: " + (", ".join(hits) if hits else "no avx512_bf16 / amx_bf16 / bf16"))
    return bool(hits), "; ".join(said)


def with_precision(ev, precision: str):
    """The same weights (the same module, no copy) behind an evaluator of ``precision``."""
    from model.evaluator import GraspEvaluator

    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision: expected 'fp32' or 'bf16', got {precision!r}")
    if ev.precision == precision:
        return ev
    return GraspEvaluator(ev.net, ev.config, ev.weights_id, device=ev.device, precision=precision)


def probe_batch(ev, n_poses: int | None = None, seed: int = 0):
    """(encoded crop, rotations, translations): a seeded box-on-table cloud, one crop on the box,
    ``n_poses`` poses near it (default :data:`SHARED_POSES` or :data:`REENCODE_POSES`)."""
    from model.pose import random_rotations

    if n_poses is None:
        n_poses = SHARED_POSES if ev.config.shared_encoding else REENCODE_POSES
    if isinstance(n_poses, bool) or int(n_poses) < 1:
        raise ValueError(f"n_poses: expected an integer >= 1, got {n_poses!r}")
    rng = np.random.default_rng(seed)
    table = np.c_[rng.uniform(-0.15, 0.15, (3000, 2)), np.zeros(3000)]
    box = rng.uniform(-0.5, 0.5, (2000, 3)) * [0.05, 0.07, 0.06]
    face = rng.integers(0, 3, len(box))
    for axis, half in ((0, 0.025), (1, 0.035)):
        box[face == axis, axis] = np.sign(box[face == axis, axis]) * half
    box[face == 2, 2] = 0.03
    box[:, 2] += 0.03
    pts = np.vstack([table, box]).astype(np.float32)
    centre = np.array([[0.0, 0.0, 0.03]], np.float32)
    enc = ev.encode(pts, centre)
    R = random_rotations(int(n_poses), rng).astype(np.float32)
    t = (centre + rng.normal(scale=0.01, size=(int(n_poses), 3))).astype(np.float32)
    return enc, R, t


def time_precisions(ev, *, repeats: int = 3, min_time_s: float = 0.2, max_repeats: int = 15, batch=None,
                    seed: int = 0) -> dict:
    """Median wall time (ms) of scoring the probe batch in fp32 and in bf16 on the calling thread,
    after one warm-up call each. The two alternate, so that a change in machine load hits both,
    for ``repeats`` rounds and then on until fp32 has run ``min_time_s`` in all (a batch of a few
    ms is noise otherwise), at most ``max_repeats`` rounds."""
    if isinstance(repeats, bool) or repeats < 1 or max_repeats < repeats:
        raise ValueError(f"repeats: expected an integer in 1..max_repeats ({max_repeats}), got {repeats!r}")
    enc, R, t = batch if batch is not None else probe_batch(ev, seed=seed)
    evs = {p: with_precision(ev, p) for p in ("fp32", "bf16")}
    for e in evs.values():  # bf16: makes the bf16 copy of the weights, outside the timing
        e.score(enc, R, t, crop=0)
    times: dict[str, list[float]] = {p: [] for p in evs}
    while len(times["fp32"]) < repeats or (sum(times["fp32"]) < 1e3 * min_time_s and len(times["fp32"]) < max_repeats):
        for p, e in evs.items():
            t0 = time.perf_counter()
            e.score(enc, R, t, crop=0)
            times[p].append(1e3 * (time.perf_counter() - t0))
    return {"fp32_ms": statistics.median(times["fp32"]), "bf16_ms": statistics.median(times["bf16"]),
            "repeats": len(times["fp32"]), "poses": len(R)}


def bf16_agreement(ev, *, batch=None, seed: int = 0) -> dict:
    """Max |fp32 - bf16| of quality, collision and ranking score of ``ev``'s weights on the probe
    batch (seeded: the same poses every start)."""
    enc, R, t = batch if batch is not None else probe_batch(ev, seed=seed)
    a = with_precision(ev, "fp32").score(enc, R, t, crop=0)
    b = with_precision(ev, "bf16").score(enc, R, t, crop=0)
    return {"max_abs_dq": float(np.max(np.abs(a.quality - b.quality))),
            "max_abs_dc": float(np.max(np.abs(a.collision - b.collision))),
            "max_abs_dscore": float(np.max(np.abs(a.score - b.score))), "poses": len(R), "seed": seed}


def recorded_check(weights_id: str, path: Path | None = None) -> dict | None:
    """The recorded bf16-vs-fp32 comparison (validation metrics and cell GSR) of these weights, or
    None when there is none. The probe batch above only screens for a checkpoint that bf16 breaks
    outright; whether bf16 keeps the grasps that succeed is only known from such a record."""
    import json

    path = CHECKS if path is None else Path(path)
    try:
        table = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable JSON table of precision checks ({e})") from e
    entry = table.get(str(weights_id)) if isinstance(table, dict) else None
    return entry if isinstance(entry, dict) else None
