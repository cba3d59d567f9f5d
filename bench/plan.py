"""Planning latency, like the paper's planning-time figure (experiment.tex, Fig. "Planning latency").

(a) CEM planning time versus the number of crops N_q (local scene queries) per observation:
    encode the N_q crops + antipodal seeds + CEM (paper budget: 256 seeds + 10 x 128 samples per
    crop), all crops refined together. Crop centres come from instance labels, so segmentation is
    excluded, as in the paper.
(b) Latency per query point versus the number of grasps N_g scored at one crop, including the
    per-query preprocessing (crop + encode): rank N_g given candidates.

Models: every evaluator the service can serve (CONVENTIONS.md, "Model names"): EquiGQNet (encode
once, rotate features), the re-encoding early-fusion ablation (c), PointNetGPD as published and
our light PointNetGPD-style model (both re-read the closing region of every candidate), and
GraspGen-style late fusion. All run in one process at the same precision (``precision``, passed to
``GraspEvaluator.load``), the same torch thread count and the same crop centres; ratios
("x vs ref", ``speedup``) are taken within the run against EquiGQNet, so the load of the machine
at the time cancels as far as it can. Weights: the shipped ``model/weights/<name>.pt`` where it
exists, else a seeded random init (timing only), or a checkpoint per model (``weights``); the
report says which each model ran.

Re-encoding is slow on a CPU (a full network pass per candidate), so configurations listed in
``slow`` are timed on fewer candidates (``slow_seeds`` + ``slow_iterations`` x ``slow_samples``
per crop in (a), at most ``slow_ng`` grasps in (b)) and extrapolated at their measured cost per
evaluation to the SAME number of evaluations the reference model did (EquiGQNet by default).
Such rows are marked "extrap." in the table and drawn hollow and dashed in the plot.
``pointnetgpd_published`` is in ``slow`` by default as well as (c): measured per evaluation on
the 2-core Xeon (AVX-512 + AMX) with two training jobs loading both cores, 1 thread, shipped weights
(random init for the published PointNetGPD, which has none yet), one crop of ``bench_scene``:

    model                   fp32 ms/eval   bf16 ms/eval
    equigqnet               0.79           0.22
    pointnetgpd_light       0.62           0.29
    graspgen                0.009          0.004
    early_fusion_c          7.3            6.8
    pointnetgpd_published   11.8           6.9      (T-Net + 64-128-1024 on 750 of 2,048 points)

so the full sweep (N_q = 1 + 2 + 5 + 10 crops x 1,536 evaluations) would take ~5.5 min per repeat
for the published PointNetGPD alone, more than every other model together; its per-evaluation
cost does not depend on the number of candidates (one independent pass each), which is what the
extrapolation assumes. ``pointnetgpd_light`` costs what EquiGQNet costs and is timed in full.

``cells`` adds the robot cell's own planning time next to the bench: per-attempt client wall time
of ``/encode`` + ``/plan`` (``attempts[i].time.encode_s + plan_s`` in the replay episode logs,
``clients/replay/report.py``) and the server's share (``timings.total_ms`` of both responses),
with the bench's time for the same model at the N_q nearest to the cell's crops per attempt. The
cell plans with its own settings (scene tests, image seeds, its thread count), so the two are
context for each other, not the same measurement.

A model may be benched under a variant label ``CONFIG@VARIANT`` (e.g. ``equigqnet@k64``) with its
own checkpoint in ``weights``: two checkpoints of one config (the served EquiGQNet and a cheaper
retrained one) then run side by side in one process. ``reference`` picks the model every ratio is
taken against (default EquiGQNet).

Run: ``equigq bench plan`` (the CLI calls :func:`main`).
"""
from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass, asdict
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["main", "bench_scene", "cell_times"]

#: every evaluator the service can serve (CONVENTIONS.md, "Model names"); the first is the reference
DEFAULT_CONFIGS = ("equigqnet", "early_fusion_c", "pointnetgpd_published", "pointnetgpd_light", "graspgen")
#: re-encoding models too slow per evaluation on a CPU for the full sweep (module docstring)
DEFAULT_SLOW = ("early_fusion_c", "pointnetgpd_published")
REFERENCE = "equigqnet"
#: issue 17's aims for EquiGQNet's CEM speed-up at N_q = 5 (the paper: 6.9x over PointNetGPD, 15x over (c))
TARGETS = {"early_fusion_c": 15.0, "pointnetgpd_published": 3.0, "pointnetgpd_light": 1.5}
PAPER = "paper (N_q = 5, GPU): EquiGQNet 0.478 s, PointNetGPD 3.308 s (6.9x), ablation (c) 7.222 s (15x), late fusion 0.254 s"


def bench_scene(n_objects: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A table (z = 0) with ``n_objects`` boxes and cylinders 8-12 cm apart on a grid.

    Returns (points (N, 3) float32 world frame, labels (N,) int with -1 = table,
    centroids (n_objects, 3) of each object's points)."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n_objects)))
    pitch = 0.16
    parts, labels = [], []
    half = pitch * side / 2 + 0.1
    n_tab = 6000 * side * side
    parts.append(np.c_[rng.uniform(-half, half, size=(n_tab, 2)), np.zeros(n_tab)])
    labels.append(np.full(n_tab, -1))
    for i in range(n_objects):
        cx, cy = (i % side - (side - 1) / 2) * pitch, (i // side - (side - 1) / 2) * pitch
        h = rng.uniform(0.05, 0.12)
        n = 3000
        if i % 2 == 0:
            sx, sy = rng.uniform(0.03, 0.07, size=2)
            u = rng.uniform(-0.5, 0.5, size=(n, 3)) * [sx, sy, h]
            face = rng.integers(0, 5, n)  # top, -x, +x, -y, +y
            u[face == 0, 2] = h / 2
            u[face == 1, 0], u[face == 2, 0] = -sx / 2, sx / 2
            u[face == 3, 1], u[face == 4, 1] = -sy / 2, sy / 2
            pts = u + [cx, cy, h / 2]
        else:
            r = rng.uniform(0.02, 0.035)
            a = rng.uniform(0, 2 * np.pi, n)
            pts = np.c_[cx + r * np.cos(a), cy + r * np.sin(a), rng.uniform(0, h, n)]
            top = rng.random(n) < 0.2
            rr = r * np.sqrt(rng.random(top.sum()))
            b = rng.uniform(0, 2 * np.pi, top.sum())
            pts[top] = np.c_[cx + rr * np.cos(b), cy + rr * np.sin(b), np.full(top.sum(), h)]
        parts.append(pts)
        labels.append(np.full(n, i))
    pts = np.concatenate(parts) + rng.normal(scale=0.001, size=(sum(len(p) for p in parts), 3))
    lab = np.concatenate(labels)
    cents = np.stack([pts[lab == i].mean(0) for i in range(n_objects)]) if n_objects else np.zeros((0, 3))
    return pts.astype(np.float32), lab, cents.astype(np.float32)


@dataclass
class Row:
    part: str  # "a" (vs N_q) or "b" (vs N_g)
    config: str
    x: int  # N_q or N_g
    mode: str  # "measured" or "extrap."
    evaluations: int  # network evaluations the time stands for
    measured_evaluations: int  # evaluations actually run
    encode_s: float
    sample_s: float
    score_s: float  # CEM rounds (a) or ranking (b); extrapolated for "extrap." rows
    total_p50: float
    total_p95: float
    per_eval_ms: float

    @property
    def per_query(self) -> float:
        return self.total_p50 / (self.x if self.part == "a" else 1)


def _machine(ev) -> dict:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    dev = str(ev.device)
    if ev.device.type == "cuda":
        dev += f" ({torch.cuda.get_device_name(ev.device)})"
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "device": dev, "dtype": {"fp32": "float32", "bf16": "bfloat16"}[ev.precision]}


def _pcts(xs: list[float]) -> tuple[float, float]:
    a = np.asarray(xs)
    return float(np.percentile(a, 50)), float(np.percentile(a, 95))


def _time_cem(ev, pts, centers, params, seed, repeats) -> tuple[list[float], object, float]:
    """(totals per repeat, last PlanResult, encode seconds of the last repeat)."""
    from planners import plan_cem

    totals, res, t_enc = [], None, 0.0
    for r in range(repeats):
        t0 = time.perf_counter()
        enc = ev.encode(pts, centers)
        t_enc = time.perf_counter() - t0
        # the paper's planner (no scene tests, its 3-D normal-pair seeds), as the paper's figure
        # times it; what the scene tests add is `equigq bench admissibility`
        res = plan_cem(ev, enc, params=params, seed=seed + r, sampler="normal_pairs")
        totals.append(time.perf_counter() - t0)
    return totals, res, t_enc


def model_label(label: str) -> str:
    """``CONFIG`` or ``CONFIG@VARIANT`` with the config's alias resolved; ValueError naming
    ``configs`` for an unknown config or an empty variant."""
    from model.config import get_config

    base, at, variant = str(label).partition("@")
    if at and not variant.strip():
        raise ValueError(f"configs: empty variant in {label!r} (give CONFIG@VARIANT)")
    return get_config(base.strip()).name + (f"@{variant.strip()}" if at else "")


def _base(label: str) -> str:
    return label.partition("@")[0]


def _check_weights(weights: Mapping[str, Any] | None, configs: Sequence[str]) -> dict[str, Path]:
    """``{model label: checkpoint}`` validated before anything is timed: known model, one of
    ``configs``, an existing ``.pt``/``.pth`` holding that model (aliases resolved); every variant
    label (``CONFIG@VARIANT``) has one."""
    import torch

    from model.config import get_config

    out: dict[str, Path] = {}
    for key, path in (weights or {}).items():
        try:
            name = model_label(key)
        except ValueError:
            raise ValueError(f"weights: unknown model {key!r} (give NAME=PATH with NAME one of "
                             f"{list(configs)})") from None
        if name not in configs:
            raise ValueError(f"weights: model {key!r} is not among the benched configs {list(configs)}")
        if name in out:
            raise ValueError(f"weights: model {name!r} given twice")
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"weights: no checkpoint file at {str(path)!r} (for {name})")
        if path.suffix not in (".pt", ".pth"):
            raise ValueError(f"weights: checkpoint {str(path)!r} must end in .pt or .pth")
        try:
            held = torch.load(path, map_location="cpu", weights_only=True)["config"]["name"]
        except Exception as e:  # not a checkpoint of ours: say which argument, not a torch traceback
            raise ValueError(f"weights: {str(path)!r} is not a model checkpoint ({type(e).__name__}: {e})") from None
        try:
            held_name = get_config(held).name
        except ValueError:
            held_name = held
        if held_name != _base(name):
            raise ValueError(f"weights: {str(path)!r} holds model {held!r}, not {_base(name)!r}")
        out[name] = path
    missing = [c for c in configs if "@" in c and c not in out]
    if missing:
        raise ValueError(f"weights: the variant labels {missing} need a checkpoint each (give LABEL=PATH)")
    return out


def _check_cells(cells: Mapping[str, Any] | None) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for label, folder in (cells or {}).items():
        if not str(label).strip():
            raise ValueError("cells: empty label (give LABEL=REPLAY_DIR)")
        folder = Path(folder)
        if not folder.is_dir():
            raise ValueError(f"cells: {str(folder)!r} (label {label!r}) is not a folder")
        if not any(folder.rglob("*.msgpack")):
            raise ValueError(f"cells: no replay episode logs (*.msgpack) below {str(folder)!r} (label {label!r})")
        out[str(label)] = folder
    return out


def cell_times(folder: str | Path) -> list[dict]:
    """Per-attempt planning time of the replay episode logs below ``folder``, one dict per
    evaluator: client wall time of ``/encode`` + ``/plan`` (what the robot waits for, HTTP
    included) and the server's own handling time, in seconds, with the crops per attempt."""
    from clients.replay.report import load_logs
    from model.config import ALIASES

    by_ev: dict[str, list[dict]] = {}
    for lg in load_logs([Path(folder)]):
        ev = lg.get("evaluator") or lg["server"]["name"]
        by_ev.setdefault(ALIASES.get(ev, ev), []).append(lg)
    rows = []
    for ev, logs in sorted(by_ev.items()):
        atts = [a for lg in logs for a in lg["attempts"]]
        if not atts:
            continue
        client = np.array([a["time"]["encode_s"] + a["time"]["plan_s"] for a in atts], float)
        server = np.array([1e-3 * (float(a["encode"]["response"]["timings"].get("total_ms", np.nan))
                                   + float(a["plan"]["response"]["timings"].get("total_ms", np.nan)))
                           for a in atts], float)
        crops = np.array([len(a["encode"]["response"]["crops"]) for a in atts], float)
        planner = logs[0]["config"]["planner"]
        rows.append({
            "evaluator": ev, "episodes": len(logs), "attempts": len(atts),
            "settings": sorted({lg["kind"] for lg in logs}), "weights_id": logs[0]["server"]["weights_id"],
            "crops_p50": float(np.median(crops)), "crops_mean": float(crops.mean()),
            "plan_s_p50": float(np.median(client)), "plan_s_mean": float(client.mean()),
            "plan_s_p95": float(np.percentile(client, 95)),
            "server_s_p50": float(np.nanmedian(server)) if np.isfinite(server).any() else float("nan"),
            "planner": {"method": planner.get("method"), "cem": planner.get("cem"), "sampler": planner.get("sampler"),
                        "admissibility": planner.get("admissibility")},
        })
    return rows


def _load(cfg: str, weights: dict[str, Path], seed: int, device: str | None, precision: str):
    import torch

    from model import GraspEvaluator

    if cfg in weights:
        dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
        return GraspEvaluator.from_checkpoint(weights[cfg], device=dev, precision=precision), str(weights[cfg])
    from model.evaluator import WEIGHTS_DIR

    ev = GraspEvaluator.load(None, config=_base(cfg), seed=seed, device=device, precision=precision)
    shipped = WEIGHTS_DIR / f"{cfg}.pt"
    src = (f"shipped {shipped.relative_to(WEIGHTS_DIR.parents[1])}" if not ev.is_random_init
           else f"RANDOM INIT (seed {seed}; no {shipped.name} ships): timing only")
    return ev, src


def main(
    *,
    configs: Sequence[str] = DEFAULT_CONFIGS,
    n_q: Sequence[int] = (1, 2, 5, 10),
    n_g: Sequence[int] = (64, 128, 256, 512, 1024, 2048),
    iterations: int = 10,
    samples: int = 128,
    seeds_per_crop: int = 256,
    slow: Sequence[str] = DEFAULT_SLOW,
    slow_seeds: int = 16,
    slow_iterations: int = 1,
    slow_samples: int = 16,
    slow_ng: int = 32,
    repeats: int = 1,
    threads: int | None = None,
    device: str | None = None,
    precision: str = "fp32",
    weights: Mapping[str, str | Path] | None = None,
    cells: Mapping[str, str | Path] | None = None,
    reference: str = REFERENCE,
    seed: int = 0,
    out: str | Path = "bench/out/plan_latency",
    quiet: bool = False,
) -> dict:
    """Run both sweeps, print the table, write ``<out>.png``, ``<out>.json`` and ``<out>.md``.

    configs: model configs (or ``CONFIG@VARIANT`` labels) to compare; reference: the model of
    extrapolation and ratios when it is among them and fully timed (else the first fully timed
    one; default EquiGQNet); n_q / n_g: sweep
    values; iterations, samples, seeds_per_crop: the CEM budget (paper 10, 128, 256); slow:
    configs timed on a reduced budget and extrapolated per evaluation (see module docstring);
    repeats: timed runs per point (p50/p95 over them); threads: torch intra-op threads (None =
    torch's default); device: "cpu"/"cuda" (None = the evaluator's default); precision: "fp32" or
    "bf16" for every model; weights: {model name: checkpoint} (others: shipped weights or random
    init); cells: {label: replay log folder} whose per-attempt planning time is reported next to
    the bench. Returns the JSON-able results dict.
    """
    import torch

    from model.config import get_config
    from planners import CEMParams, rank_candidates, sample_seeds

    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision: expected 'fp32' or 'bf16', got {precision!r}")
    if not configs:
        raise ValueError("configs: give at least one model config")
    names = [model_label(c) for c in configs]  # ValueError naming the unknown config
    if len(set(names)) != len(names):
        raise ValueError(f"configs: a model is listed twice (aliases resolved): {names}")
    configs = names
    slow = {model_label(c) for c in slow}
    try:
        reference = model_label(reference)
    except ValueError as e:
        raise ValueError(f"reference: {e}") from None
    if reference not in configs and reference != REFERENCE:
        raise ValueError(f"reference: {reference!r} is not among the benched configs {configs}")
    for name, vals in (("n_q", n_q), ("n_g", n_g)):
        if any(int(v) < 1 for v in vals):
            raise ValueError(f"{name}: values must be >= 1, got {list(vals)}")
    if isinstance(repeats, bool) or repeats < 1:
        raise ValueError(f"repeats: expected an integer >= 1, got {repeats!r}")
    if threads is not None and threads < 1:
        raise ValueError(f"threads: expected an integer >= 1, got {threads!r}")
    ckpts = _check_weights(weights, configs)
    cell_dirs = _check_cells(cells)
    if threads is not None:
        torch.set_num_threads(threads)
    full = CEMParams(iterations=iterations, samples=samples, seeds_per_crop=seeds_per_crop)
    reduced = CEMParams(iterations=slow_iterations, samples=slow_samples, seeds_per_crop=slow_seeds)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))

    max_q = max(n_q) if n_q else 1
    pts, _, centers = bench_scene(max_q, seed)
    rows: list[Row] = []
    ref_evals: dict[tuple[str, int], int] = {}  # (part, x) -> evaluations of the reference model
    fast = [c for c in configs if c not in slow]
    ref_name = reference if reference in fast else next(iter(fast), None)
    # the reference runs first: the slow models are extrapolated to the evaluations it did
    order = ([ref_name] if ref_name else []) + [c for c in configs if c != ref_name]
    machine = None
    models: dict[str, dict] = {}

    for cfg in order:
        ev, source = _load(cfg, ckpts, seed, device, precision)
        machine = machine or _machine(ev)
        models[cfg] = {"weights_id": ev.weights_id, "random_init": ev.is_random_init, "source": source,
                       "precision": ev.precision,
                       "n_parameters": ev.n_parameters, "n_points": ev.n_points, "pool_k": ev.config.pool_k,
                       "shared_encoding": ev.config.shared_encoding}
        is_slow = cfg in slow
        params = reduced if is_slow else full
        # Warm-up: first calls pay for allocator growth and kernel selection.
        _time_cem(ev, pts, centers[:1], CEMParams(iterations=1, samples=8, seeds_per_crop=8), seed, 1)
        say(f"[{cfg}] weights {ev.weights_id} ({source}), {precision} "
            f"{'reduced budget ' + str(asdict(reduced)) + ', extrapolated' if is_slow else 'full budget'}")
        for q in n_q:
            totals, res, t_enc = _time_cem(ev, pts, centers[:q], params, seed, 1 if is_slow else repeats)
            score_s = res.timings["cem"]
            per_eval = score_s / max(res.evaluations, 1)
            if is_slow:
                target = ref_evals.get(("a", q), q * full.max_evaluations_per_crop)
                t_est = t_enc + res.timings["sample"] + per_eval * target + res.timings["select"]
                rows.append(Row("a", cfg, q, "extrap.", target, res.evaluations, t_enc, res.timings["sample"],
                                per_eval * target, t_est, t_est, 1e3 * per_eval))
            else:
                if cfg == ref_name:
                    ref_evals[("a", q)] = res.evaluations
                p50, p95 = _pcts(totals)
                rows.append(Row("a", cfg, q, "measured", res.evaluations, res.evaluations, t_enc,
                                res.timings["sample"], score_s, p50, p95, 1e3 * per_eval))
            say(f"  (a) N_q={q:>2}: {rows[-1].total_p50:8.3f} s  ({rows[-1].mode}, {rows[-1].evaluations} evals, "
                f"{rows[-1].per_eval_ms:.3f} ms/eval)")
        # (b): one crop, N_g top-down antipodal candidates drawn once (outside the timing).
        enc0 = ev.encode(pts, centers[:1])
        sd = sample_seeds(enc0.points + enc0.centers[:, None], n=max(n_g), seed=seed)
        R_all, t_all = sd.rotations[0].astype(np.float32), sd.translations[0].astype(np.float32)
        for g in n_g:
            m = min(g, slow_ng) if is_slow else g
            totals = []
            for _ in range(1 if is_slow else repeats):
                t0 = time.perf_counter()
                enc = ev.encode(pts, centers[:1])
                t_enc = time.perf_counter() - t0
                res = rank_candidates(ev, enc, R_all[:m], t_all[:m], crop=0, top_k=1)
                totals.append(time.perf_counter() - t0)
            score_s = res.timings.get("score", 0.0)
            per_eval = score_s / max(res.evaluations, 1)
            if is_slow:
                target = ref_evals.get(("b", g), int(round(res.evaluations * g / m)))
                t_est = totals[-1] - score_s + per_eval * target
                rows.append(Row("b", cfg, g, "extrap.", target, res.evaluations, t_enc, 0.0, per_eval * target,
                                t_est, t_est, 1e3 * per_eval))
            else:
                if cfg == ref_name:
                    ref_evals[("b", g)] = res.evaluations
                p50, p95 = _pcts(totals)
                rows.append(Row("b", cfg, g, "measured", res.evaluations, res.evaluations, t_enc, 0.0, score_s,
                                p50, p95, 1e3 * per_eval))
            say(f"  (b) N_g={g:>4}: {rows[-1].total_p50:8.3f} s  ({rows[-1].mode}, {rows[-1].evaluations} evals)")
        del ev

    # rows in the order the caller listed the models, whatever order they ran in
    rank = {c: i for i, c in enumerate(configs)}
    rows.sort(key=lambda r: (r.part, rank[r.config]))
    cell_rows = {label: cell_times(folder) for label, folder in cell_dirs.items()}
    result = _report(rows, configs, machine, full, reduced, slow, repeats, ref_name, n_q, say, models, cell_rows)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _plot(rows, configs, out.with_suffix(".png"), machine)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    out.with_suffix(".md").write_text(result["markdown"])
    say(f"wrote {out.with_suffix('.png')}, {out.with_suffix('.json')}, {out.with_suffix('.md')}")
    return result


def _nearest(xs: Sequence[int], v: float) -> int | None:
    return min(xs, key=lambda x: (abs(x - v), x)) if xs else None


def _report(rows, configs, machine, full, reduced, slow, repeats, ref_name, n_q, say, models, cell_rows) -> dict:
    hdr = ("| part | model | N | mode | evals (run) | encode s | sample s | score s | total p50 s | total p95 s "
           "| ms/eval | x vs ref |")
    lines = [hdr, "|" + "---|" * 12]
    ref = {(r.part, r.x): r.total_p50 for r in rows if r.config == ref_name}
    # speedup[model][part][N] = model's p50 / the reference's p50 at the same N, same run: how many
    # times faster the reference is (< 1: slower)
    speedup: dict[str, dict[str, dict[str, float]]] = {}
    for r in rows:
        sp = ref.get((r.part, r.x))
        ratio = r.total_p50 / sp if sp else None
        if ratio is not None and r.config != ref_name:
            speedup.setdefault(r.config, {"a": {}, "b": {}})[r.part][str(r.x)] = ratio
        lines.append(f"| {r.part} | {r.config} | {'N_q' if r.part == 'a' else 'N_g'}={r.x} | {r.mode} | "
                     f"{r.evaluations} ({r.measured_evaluations}) | {r.encode_s:.3f} | {r.sample_s:.3f} | "
                     f"{r.score_s:.3f} | {r.total_p50:.3f} | {r.total_p95:.3f} | {r.per_eval_ms:.3f} | "
                     f"{f'{ratio:.2f}' if ratio is not None else '-'} |")
    head = [
        f"machine: {machine['cpu']} ({machine['cores']} cores), device {machine['device']}, torch {machine['torch']}, "
        f"threads {machine['threads']}, dtype {machine['dtype']} (every model), python {machine['python']}",
        f"CEM budget per crop: {full.seeds_per_crop} seeds + {full.iterations} x {full.samples} "
        f"(max {full.max_evaluations_per_crop} evals); repeats per point: {repeats} (p50/p95 over them)",
        "weights: " + "; ".join(f"{c} {m['weights_id']} ({m['source']})" for c, m in models.items()),
    ]
    if slow & set(configs):
        head.append(f"{', '.join(c for c in configs if c in slow)}: timed on {reduced.seeds_per_crop} seeds + "
                    f"{reduced.iterations} x {reduced.samples} per crop in (a) and a capped N_g in (b), then "
                    f"EXTRAPOLATED at the measured cost per evaluation to the evaluations {ref_name} ran "
                    f"('evals (run)' = extrapolated-to (actually run)). 'x vs ref' = total / {ref_name}.")
    head.append("(a) total = encode N_q crops + seeds + CEM; (b) total = crop + encode 1 crop + rank N_g (top-1).")
    head.append(PAPER)
    speed = {}
    q5 = 5 if 5 in n_q else (max(n_q) if n_q else None)
    if ref_name and q5 is not None:
        base = ref.get(("a", q5))
        for c in configs:
            r = next((r for r in rows if r.part == "a" and r.config == c and r.x == q5), None)
            if r and base and c != ref_name:
                speed[c] = r.total_p50 / base
                verdict = (f"{ref_name} is {speed[c]:.1f}x faster" if speed[c] >= 1
                           else f"{ref_name} is {1 / speed[c]:.1f}x slower")
                aim = f" (aim >= {TARGETS[c]:g}x faster)" if _base(ref_name) == REFERENCE and c in TARGETS else ""
                head.append(f"CEM at N_q={q5}: {ref_name} {base:.3f} s vs {c} {r.total_p50:.3f} s ({r.mode}) -> "
                            f"{verdict}{aim}")
    ratio_md = []
    if speedup:
        qs = sorted({r.x for r in rows if r.part == "a"})
        ratio_md = ["", f"CEM planning time of each model / {ref_name}'s, same run (> 1: {ref_name} faster)", "",
                    "| model | mode | " + " | ".join(f"N_q={q}" for q in qs) + " |", "|---|---|" + "---|" * len(qs)]
        for c in configs:
            if c in speedup:
                mode = next((r.mode for r in rows if r.config == c and r.part == "a"), "-")
                ratio_md.append(f"| {c} | {mode} | " + " | ".join(
                    f"{speedup[c]['a'][str(q)]:.2f}x" if str(q) in speedup[c]["a"] else "-" for q in qs) + " |")
    cells_md, cells_out = [], {}
    if cell_rows:
        qs = sorted({r.x for r in rows if r.part == "a"})
        cells_md = ["", "Robot cell (replay episode logs): per-attempt planning time = client wall time of /encode + "
                    "/plan (server's own time next to it), the cell's own planner settings, vs this bench at the "
                    "N_q nearest the cell's crops per attempt", "",
                    "| cell | model | attempts | crops p50 | cell plan p50 / mean / p95 s | server p50 s | "
                    "bench N_q | bench p50 s | cell / bench |", "|---|---|---|---|---|---|---|---|---|"]
        for label, crs in cell_rows.items():
            cells_out[label] = []
            for cr in crs:
                q = _nearest(qs, cr["crops_p50"])
                # the benched model with the cell's weights (a variant label), else the one of its name
                same = [c for c, m in models.items() if m["weights_id"] == cr["weights_id"]]
                benched = same[0] if same else cr["evaluator"]
                b = next((r for r in rows if r.part == "a" and r.config == benched and r.x == q), None)
                cr = {**cr, "bench_model": benched if b else None, "bench_n_q": q, "bench_p50_s": b.total_p50 if b else None,
                      "cell_over_bench": cr["plan_s_p50"] / b.total_p50 if b and b.total_p50 > 0 else None}
                cells_out[label].append(cr)
                bench_s = f"{b.total_p50:.3f}" if b else "- (not benched)"
                over = f"{cr['cell_over_bench']:.2f}" if cr["cell_over_bench"] else "-"
                cells_md.append(
                    f"| {label} | {benched if b else cr['evaluator']} | {cr['attempts']} | {cr['crops_p50']:g} | "
                    f"{cr['plan_s_p50']:.3f} / {cr['plan_s_mean']:.3f} / {cr['plan_s_p95']:.3f} | "
                    f"{cr['server_s_p50']:.3f} | {q if b else '-'} | {bench_s} | {over} |")
    md = "\n".join(head) + "\n\n" + "\n".join(lines) + "\n" + "\n".join(ratio_md + cells_md) + "\n"
    say("")
    say(md)
    return {"machine": machine, "precision": {"float32": "fp32", "bfloat16": "bf16"}[machine["dtype"]],
            "cem_full": asdict(full), "cem_reduced": asdict(reduced), "slow": sorted(slow),
            "repeats": repeats, "reference": ref_name, "models": models, "rows": [asdict(r) for r in rows],
            "speedup": speedup, "speedup_at_nq": {"n_q": q5, **speed}, "cells": cells_out, "markdown": md}


def _plot(rows, configs, path: Path, machine) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    colors = dict(zip(configs, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for ax, part, xl, yl in ((axes[0], "a", "N_q (crops per observation)", "planning time (s)"),
                             (axes[1], "b", "N_g (grasps scored at one crop)", "latency per query (s)")):
        for c in configs:
            rs = sorted((r for r in rows if r.part == part and r.config == c), key=lambda r: r.x)
            if not rs:
                continue
            ext = rs[0].mode == "extrap."
            ax.plot([r.x for r in rs], [r.total_p50 for r in rs], ls="--" if ext else "-", marker="o",
                    mfc="none" if ext else colors[c], color=colors[c], label=c + (" (extrapolated)" if ext else ""))
        ax.set_xscale("log", base=2)
        xs = sorted({r.x for r in rows if r.part == part})
        ax.set_xticks(xs, [str(x) for x in xs])
        ax.minorticks_off()
        ax.set_yscale("log")
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(True, which="both", alpha=0.3)
        ax.set_title(f"({part}) " + ("CEM planning time vs N_q" if part == "a" else "latency vs N_g"))
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{machine['device']}, torch {machine['torch']}, {machine['threads']} threads, {machine['dtype']}",
                 fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
