"""`equigq eval`: the paper's Table III on a validation folder and the grasp-robustness map.

``equigq eval --weights W [--weights W2 ...] --data VAL`` (or ``equigq eval table ...``) prints
accuracy at 0.5, AP and AUROC of the predicted robustness q against the ground truth binarised at
0.5, plus collision accuracy. Grasps are scored through ``GraspEvaluator`` exactly as the service
scores them: one crop per object at its mask centroid, no augmentation, fp32.

``equigq eval map`` fixes a top-down grasp orientation and height over one validation object and
scores a dense grid of planar translations; the ground-truth panel comes from the simulator
(``sim.trial.label_grasp`` on a coarser grid, same perturbation protocol as the dataset).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import typer

app = typer.Typer(no_args_is_help=True)

#: the paper's Table III rows for the models this project trains (percent).
PAPER = {"equigqnet": (91.23, 85.70, 96.27), "early_fusion_c": (91.37, 85.98, 96.24),
         "pointnetgpd_published": (91.09, 84.17, 95.99), "graspgen": (88.35, 76.89, 93.32)}


def evaluate_checkpoint(weights: Path, data: Path, device: str = "cpu", progress: bool = False,
                        without_table: bool = False, precision: str = "fp32") -> dict:
    """Table III metrics of one checkpoint on one dataset folder (see module docstring).
    ``without_table``: score on the objects' points only (label >= 0), the clouds as the renderer
    made them before camera v2 (26e1f2a): how the v1 checkpoints were trained and first measured.
    ``precision``: what scoring runs in (fp32 | bf16; encoding stays fp32), as the service's
    ``EQUIGQ_PRECISION`` does: the validation half of a bf16 check (model/weights/precision_checks.json)."""
    from model.evaluator import GraspEvaluator
    from model.metrics import table_iii
    from sim.trainset import GraspTrainSet, score_objects, table_admissible_mask

    ev = GraspEvaluator.from_checkpoint(weights, device=device, precision=precision)
    src = GraspTrainSet(data, ev.n_points, ev.crop_radius, augment=False, grasps_per_crop=1 << 30,
                        progress=progress)
    q, c, qg, cg, adm = [], [], [], [], []
    import time

    t0 = time.perf_counter()
    for oi, _enc, res in score_objects(ev, src, without_table=without_table, progress=progress):
        rows = src.objects[oi].grasps
        q.append(res.quality)
        c.append(res.collision)
        qg.append(src.q[rows])
        cg.append(src.c[rows])
        adm.append(table_admissible_mask(src.R[rows], src.t[rows]))
    q, qg, c, cg, adm = (np.concatenate(a) for a in (q, qg, c, cg, adm))
    m = table_iii(q, qg, c, cg)
    m.update(supplementary_metrics(q, qg, c, cg))
    # The poses the default planner asks about: it drops the rest (the hand in the table) unscored.
    sub_m = table_iii(q[adm], qg[adm], c[adm], cg[adm])
    sub_s = supplementary_metrics(q[adm], qg[adm], c[adm], cg[adm])
    m.update({f"adm_{k}": v for k, v in sub_m.items() if k != "pos_rate"},
             adm_auroc_free=sub_s["auroc_free"], adm_pos_rate=sub_m["pos_rate"])
    m.update(model=ev.name, weights=str(weights), weights_id=ev.weights_id, data=str(data), without_table=without_table,
             precision=precision,
             dropped_occluded=src.dropped, seconds=round(time.perf_counter() - t0, 1))
    return m


def _pct(x) -> str:
    return "   n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:6.2f}"


def supplementary_metrics(q: np.ndarray, q_gt: np.ndarray, c: np.ndarray, c_gt: np.ndarray) -> dict:
    """Not in the paper's Table III. About two thirds of the candidates collide, and a model that
    only learns "collides -> q = 0" already ranks well overall, so two harder views are added:
    ``*_free``: AP / AUROC of q on the collision-free grasps only (is this grasp robust?), and
    ``auroc_score``: AUROC of the planners' ranking score q(1-c) on all grasps."""
    from model.metrics import average_precision, binarize, roc_auc

    y, free = binarize(q_gt), c_gt < 0.5
    ok = 0 < y[free].sum() < free.sum()  # both classes present
    return {"n_free": int(free.sum()),
            "ap_free": average_precision(y[free], q[free]) if ok else float("nan"),
            "auroc_free": roc_auc(y[free], q[free]) if ok else float("nan"),
            "auroc_score": roc_auc(y, q * (1 - c))}


def _columns(rows: list[dict], cols: list[tuple[str, str]], count: tuple[str, str]) -> str:
    """A "Method" column, then one percentage column per (header, row key), then a count column."""
    head = f"{'Method':<16} " + " ".join(f"{h:>{max(8, len(h))}}" for h, _ in cols) + f" {count[0]:>7}"
    lines = [head, "-" * len(head)]
    lines += [f"{r['model']:<16} " + " ".join(f"{_pct(r[k]):>{max(8, len(h))}}" for h, k in cols) + f" {r[count[1]]:>7}"
              for r in rows if count[1] in r]
    return "\n".join(lines)


def format_supplementary(rows: list[dict]) -> str:
    return _columns(rows, [("AP free(%)", "ap_free"), ("AUROC free(%)", "auroc_free"),
                           ("AUROC q(1-c)(%)", "auroc_score")], ("n free", "n_free"))


def format_admissible(rows: list[dict]) -> str:
    return _columns(rows, [("Acc.(%)", "adm_acc"), ("AP(%)", "adm_ap"), ("AUROC(%)", "adm_auroc"),
                           ("CollAcc(%)", "adm_coll_acc"), ("AUROC free(%)", "adm_auroc_free")], ("n", "adm_n"))


def format_table(rows: list[dict], paper: bool = True) -> str:
    head = f"{'Method':<16} {'Acc.(%)':>8} {'AP(%)':>8} {'AUROC(%)':>9} {'CollAcc(%)':>11} {'n':>7}"
    if paper:
        head += "   paper Acc/AP/AUROC"
    lines = [head, "-" * len(head)]
    for r in rows:
        line = f"{r['model']:<16} {_pct(r['acc']):>8} {_pct(r['ap']):>8} {_pct(r['auroc']):>9} {_pct(r['coll_acc']):>11} {r['n']:>7}"
        if paper and r["model"] in PAPER:
            line += "   " + " / ".join(f"{v:.2f}" for v in PAPER[r["model"]])
        lines.append(line)
    if rows:
        lines.append(f"ground truth binarised at 0.5: {100 * rows[0]['pos_rate']:.1f} % positive")
    return "\n".join(lines)


def _table(weights: list[Path], data: Path, json_out: Path | None, device: str, without_table: bool = False,
           precision: str = "fp32") -> None:
    if not weights:
        raise typer.BadParameter("give at least one --weights checkpoint", param_hint="--weights")
    if data is None:
        raise typer.BadParameter("give the validation folder", param_hint="--data")
    if precision not in ("fp32", "bf16"):
        raise typer.BadParameter(f"expected fp32 or bf16, got {precision!r}", param_hint="--precision")
    rows = []
    for w in weights:
        try:
            rows.append(evaluate_checkpoint(w, data, device, progress=True, without_table=without_table,
                                            precision=precision))
        except ValueError as e:
            raise typer.BadParameter(str(e)) from e
    typer.echo(format_table(rows))
    typer.echo("\nsupplementary: q on collision-free grasps only; the planners' score q(1-c) on all grasps")
    typer.echo(format_supplementary(rows))
    typer.echo("\nsupplementary: the grasps the default planner can ask about (the hand clears the table by "
               "admissibility's clearance_m; it drops the others unscored)")
    typer.echo(format_admissible(rows))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(rows, indent=1))
        typer.echo(f"wrote {json_out}")


_W = typer.Option(None, "--weights", "-w", help="checkpoint(s) (.pt); repeat for several models")
_D = typer.Option(None, "--data", help="validation dataset folder")
_J = typer.Option(None, "--json", help="also write the rows as JSON")
_T = typer.Option(False, "--without-table", help="score on the object points only: data v1's clouds as the v1 "
                  "checkpoints saw them (the renderer dropped the table until camera v2)")
_P = typer.Option("fp32", "--precision", help="scoring precision, fp32 | bf16 (encoding stays fp32), as the "
                  "service's EQUIGQ_PRECISION")


@app.callback(invoke_without_command=True)
def main(ctx: typer.Context, weights: list[Path] = _W, data: Path = _D, json_out: Path = _J,
         device: str = typer.Option("cpu"), without_table: bool = _T, precision: str = _P) -> None:
    """Table III of the given checkpoints on a validation folder (sub-command ``map``: robustness map)."""
    if ctx.invoked_subcommand is None:
        _table(weights or [], data, json_out, device, without_table, precision)


@app.command("table")
def table(weights: list[Path] = _W, data: Path = _D, json_out: Path = _J, device: str = typer.Option("cpu"),
          without_table: bool = _T, precision: str = _P) -> None:
    """Same as ``equigq eval --weights ... --data ...``."""
    _table(weights or [], data, json_out, device, without_table, precision)


# -- robustness map ----------------------------------------------------------------------------
def top_down_rotation(yaw: float) -> np.ndarray:
    """Approach z = -world z, closing axis x at ``yaw`` in the table plane, y = z x x."""
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], axis=1)


def map_grid(center: np.ndarray, extent: float, n: int, height: float) -> np.ndarray:
    """(n*n, 3) TCP positions on a square grid of side ``extent`` around ``center`` (x fastest)."""
    u = np.linspace(-extent / 2, extent / 2, n)
    xx, yy = np.meshgrid(center[0] + u, center[1] + u)
    return np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, height)], 1)


def ground_truth_map(spec, positions: np.ndarray, R: np.ndarray, n_trials: int, seed: int,
                     progress: bool = True) -> np.ndarray:
    """Simulated robustness (0 when in collision) of each top-down grasp over the object."""
    from model.pose import Pose
    from sim.gripper import Gripper
    from sim.scene import build_scene
    from sim.trial import label_grasp
    from sim.world import World

    world = World()
    try:
        scene = build_scene(spec, world)
        gripper = Gripper(world)
        state = world.save_state()
        rng = np.random.default_rng(seed)
        out = np.zeros(len(positions))
        it = range(len(positions))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="ground truth", unit="grasp", leave=False)
        for i in it:
            out[i] = label_grasp(scene, gripper, Pose(R, positions[i].astype(np.float64)), 0, rng, state,
                                 n_trials).robustness
        return out
    finally:
        world.close()


def map_rank_correlation(q: np.ndarray, gt: np.ndarray) -> float:
    """Spearman's rho between predicted q and the simulated robustness at the same grid points
    (ties averaged); NaN when either is constant (no ranking to compare)."""
    from scipy.stats import spearmanr

    q, gt = np.ravel(q), np.ravel(gt)
    if np.ptp(q) == 0 or np.ptp(gt) == 0:
        return float("nan")
    return float(spearmanr(q, gt).statistic)


def _cached_ground_truth(path: Path, key: dict) -> np.ndarray | None:
    """The simulated grid of an earlier run with the same object, pose, grid and trials (the
    simulation is seeded, so it would come out the same; it is the slow part of the map)."""
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if old.get("ground_truth") is None or any(old.get(k) != v for k, v in key.items()):
        return None
    typer.echo(f"ground truth reused from {path}")
    return np.asarray(old["ground_truth"], np.float64)


def _panel_labels(names: list[str], weights_ids: list[str]) -> list[str]:
    """One distinct label per checkpoint (they key the JSON grids): the model name, plus the
    weights id where two checkpoints of one model are compared, plus the position if even that repeats."""
    labels = [n if names.count(n) == 1 else f"{n} {i[:6]}" for n, i in zip(names, weights_ids)]
    return [lab if labels.count(lab) == 1 else f"{lab} #{k + 1}" for k, lab in enumerate(labels)]


@app.command("map")
def robustness_map(
    weights: list[Path] = _W,
    out: Path = typer.Option(Path("robustness_map.png"), help="PNG to write (a .json with the grids goes next to it)"),
    object_id: str | None = typer.Option(None, help="object of the val split (default: the first usable one)"),
    object_set: str = typer.Option("mixed", help="object set of --object-id (mixed: pybullet and household ids "
                                   "alike, the same scene as their own set's)"),
    scene_seed: int = typer.Option(0, help="seed of the isolated scene (object pose)"),
    yaw_deg: float = typer.Option(0.0, help="closing-axis direction in the table plane"),
    extent: float = typer.Option(0.12, help="side of the square grid, m"),
    grid: int = typer.Option(41, help="prediction grid points per side"),
    gt_grid: int = typer.Option(15, help="ground-truth grid points per side (simulated: keep it small)"),
    trials: int = typer.Option(10, help="physics trials per ground-truth grasp (paper 25)"),
    no_gt: bool = typer.Option(False, "--no-gt", help="predictions only (no simulation)"),
    seed: int = typer.Option(0),
) -> None:
    """Grasp-robustness map: fixed top-down orientation and height, dense grid of planar translations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from model.evaluator import GraspEvaluator
    from sim.clutter import isolated_scene
    from sim.objects import load_object_set
    from sim.trainset import TABLE_PLANE, scene_cloud

    if not weights:
        raise typer.BadParameter("give at least one --weights checkpoint", param_hint="--weights")
    oid = object_id or load_object_set("pybullet").usable_ids("val")[0]
    try:
        spec = isolated_scene(oid, scene_seed, object_set=object_set)
    except (KeyError, ValueError) as e:
        raise typer.BadParameter(f"{oid!r} is not an object of set {object_set!r}: {e}", param_hint="--object-id") from e
    if not spec.objects:
        raise typer.BadParameter(f"object {oid} rolled off the table with seed {scene_seed}; try another --scene-seed")
    pts, lab = scene_cloud(spec.to_json())
    obj = pts[lab == 0]
    if len(obj) == 0:
        raise typer.BadParameter(f"object {oid} is not visible from the scene camera")
    centroid = obj.astype(np.float64).mean(0)
    # TCP at the centroid height, but never deeper than 3 cm below the top: the fingers are 5 cm long.
    height = float(max(centroid[2], obj[:, 2].max() - 0.03))
    R = top_down_rotation(math.radians(yaw_deg))
    P = map_grid(centroid, extent, grid, height)
    Pg = map_grid(centroid, extent, gt_grid, height)
    names, ids, maps, at_gt = [], [], [], []
    for w in weights:
        ev = GraspEvaluator.from_checkpoint(w)
        enc = ev.encode(pts, centroid[None].astype(np.float32), plane=TABLE_PLANE)
        res = ev.score(enc, np.repeat(R[None], len(P), 0), P, crop=0)
        names.append(ev.name)
        ids.append(ev.weights_id)
        maps.append(res.quality.reshape(grid, grid))
        at_gt.append(ev.score(enc, np.repeat(R[None], len(Pg), 0), Pg, crop=0).quality)
    labels = _panel_labels(names, ids)
    panels = list(zip(labels, maps))
    gt = None
    key = {"object_id": oid, "scene_seed": scene_seed, "yaw_deg": yaw_deg, "height": height, "extent": extent,
           "gt_grid": gt_grid, "gt_trials": trials, "seed": seed}
    if not no_gt:
        gt = _cached_ground_truth(out.with_suffix(".json"), key)
        if gt is None:
            gt = ground_truth_map(spec, Pg, R, trials, seed).reshape(gt_grid, gt_grid)
    rho = {lab: map_rank_correlation(q, gt) for lab, q in zip(labels, at_gt)} if gt is not None else {}
    ncol = 1 + (gt is not None) + len(panels)
    fig, axes = plt.subplots(1, ncol, figsize=(2.6 * ncol, 2.9), squeeze=False)
    axes = axes[0]
    lim = [centroid[0] - extent / 2, centroid[0] + extent / 2, centroid[1] - extent / 2, centroid[1] + extent / 2]
    sel = (np.abs(pts[:, 0] - centroid[0]) <= extent / 2) & (np.abs(pts[:, 1] - centroid[1]) <= extent / 2)
    axes[0].scatter(pts[sel, 0], pts[sel, 1], c=pts[sel, 2], s=6, cmap="viridis")
    axes[0].set_title("height map", fontsize=9)
    col = 1
    if gt is not None:
        axes[col].imshow(gt, origin="lower", extent=lim, vmin=0, vmax=1, cmap="magma")
        axes[col].set_title(f"GT ({trials} trials)", fontsize=9)
        col += 1
    for name, m in panels:
        im = axes[col].imshow(m, origin="lower", extent=lim, vmin=0, vmax=1, cmap="magma")
        axes[col].set_title(name + (f"\nSpearman {rho[name]:.2f}" if name in rho else ""), fontsize=9)
        col += 1
    for ax in axes:
        ax.set_xlim(lim[0], lim[1])
        ax.set_ylim(lim[2], lim[3])
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=list(axes), shrink=0.8, label="q")
    fig.suptitle(f"{oid}: top-down, yaw {yaw_deg:g} deg, TCP z {height:.3f} m, {extent * 100:.0f} cm grid", fontsize=9)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
    side = {**key, "centroid": centroid.tolist(), "predictions": {n: m.round(4).tolist() for n, m in panels},
            "ground_truth": gt.round(4).tolist() if gt is not None else None, "rank_correlation": rho}
    out.with_suffix(".json").write_text(json.dumps(side))
    for lab, r in rho.items():
        typer.echo(f"{lab}: Spearman rank correlation of q with the simulated robustness over the "
                   f"{gt_grid}x{gt_grid} grid: {r:.3f}")
    typer.echo(f"wrote {out}" + ("" if gt is not None else " (predictions only: --no-gt)"))
