"""`equigq data` sub-commands: generate and onpolicy (resumable), stats, verify. Heavy imports stay inside."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(no_args_is_help=True)

#: options `generate` and `onpolicy` share (the same protocol knobs, named and explained once)
Trials = Annotated[int, typer.Option(help="physics trials per collision-free grasp (paper: 25)")]
EarlyStop = Annotated[int, typer.Option(help="stop after k unanimous trials (0 = full protocol)")]
MinObjects = Annotated[int, typer.Option(help="fewest objects per scene (paper: 1)")]
MaxObjects = Annotated[int, typer.Option(help="most objects per scene (paper: 12)")]


@app.command("generate")
def generate(
    out: Annotated[Path, typer.Option(help="dataset folder (one split per folder); resumes when it exists")],
    split: Annotated[str, typer.Option(help="object split: train, val or test")] = "train",
    scenes: Annotated[int, typer.Option(help="total scenes wanted in the folder")] = 100,
    scenes_per_shard: Annotated[int, typer.Option(help="scenes per shard (a kill loses at most one per worker)")] = 2,
    seed: Annotated[int, typer.Option(help="base seed; scene i uses a seed derived from (seed, split, i)")] = 0,
    object_set: Annotated[str, typer.Option(help="'pybullet', 'household', 'mixed' (both, the v2 data) or a folder "
                                                  "of .urdf/.obj/.stl objects")] = "pybullet",
    grasps_per_object: Annotated[int, typer.Option(help="candidates per object instance (paper: 100)")] = 100,
    trials: Trials = 25,
    early_stop: EarlyStop = 0,
    min_objects: MinObjects = 1,
    max_objects: MaxObjects = 12,
    workers: Annotated[int, typer.Option(help="worker processes (0 = all cores)")] = 0,
    mix: Annotated[str, typer.Option(help="sampler mix: 'paper' (50/25/25) or 'v2' (+30 % near-miss and CEM-shaped "
                                          "grasps, data/README.md)")] = "paper",
    label: Annotated[str, typer.Option(help="label protocol: 'full' (the paper's trials) or 'fast' (cheaper physics "
                                            "and stopping, agreement measured in data/README.md)")] = "full",
    settle: Annotated[str, typer.Option(help="how scenes settle (sim.scene.SETTLES): 'v1' (every folder so far) or "
                                             "'rest' (kept only once nothing moves, clients/replay/RESULTS.md U)")] = "v1",
) -> None:
    """Generate labelled grasps into shards; rerun the same command to resume."""
    import logging

    from sim.dataset import GenerationConfig, format_stats, generate as gen, stats

    logging.basicConfig(level=logging.WARNING)
    try:
        cfg = GenerationConfig(split=split, n_scenes=scenes, scenes_per_shard=scenes_per_shard, seed=seed,
                               object_set=object_set, grasps_per_object=grasps_per_object,
                               n_objects=(min_objects, max_objects), n_trials=trials, early_stop=early_stop, mix=mix,
                               label=label, settle=settle)
        gen(cfg, out, workers=workers or None)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from e
    typer.echo(format_stats(stats(out)))


#: OnPolicyConfig field -> the `equigq data onpolicy` option that sets it (to name it in a refusal)
_ONPOLICY_OPTIONS = {"weights_id": "--weights", "split": "--split", "seed": "--seed", "object_set": "--object-set",
                     "n_objects": "--min-objects / --max-objects", "n_trials": "--trials", "early_stop": "--early-stop",
                     "label": "--label", "picks_per_object": "--picks-per-object", "scene_seeds": "--scene-seeds",
                     "cem": "--cem-iterations / --cem-samples / --cem-seeds / --cem-elite-frac / --seed-noise-deg",
                     "max_approach_deg": "--max-approach-deg", "sampler": "--sampler", "pool": "--pool",
                     "distinct_m": "--distinct-mm", "distinct_deg": "--distinct-deg", "precision": "--precision",
                     "n_scenes": "--scenes", "workers": "--workers", "threads": "--threads", "weights": "--weights",
                     "iterations": "--cem-iterations", "samples": "--cem-samples", "seeds_per_crop": "--cem-seeds",
                     "elite_frac": "--cem-elite-frac", "seed_noise_deg": "--seed-noise-deg"}


@app.command("onpolicy")
def onpolicy(
    weights: Annotated[Path, typer.Option(help="checkpoint (.pt) of the network whose own picks are labelled")],
    out: Annotated[Path, typer.Option(help="dataset folder of the picks (one scene per shard); resumes when it exists")],
    split: Annotated[str, typer.Option(help="object split of the scenes: train, val or test")] = "train",
    scenes: Annotated[int, typer.Option(help="total scenes wanted in the folder")] = 10,
    seed: Annotated[int, typer.Option(help="base seed; scene i uses a seed derived from (seed, split, i)")] = 0,
    scene_seeds: Annotated[str, typer.Option(help="'onpolicy': scenes the generator never makes (default); "
                                                  "'generate': the generator's scene i of the same --seed/--split")] = "onpolicy",
    object_set: Annotated[str, typer.Option(help="'pybullet', 'household', 'mixed' (the v2 data) or a folder of "
                                                  "objects")] = "mixed",
    picks_per_object: Annotated[int, typer.Option(help="best distinct planner picks labelled per object")] = 4,
    trials: Trials = 25,
    early_stop: EarlyStop = 5,
    label: Annotated[str, typer.Option(help="label protocol: 'full' or 'fast' (data/v2/train's)")] = "fast",
    min_objects: MinObjects = 1,
    max_objects: MaxObjects = 12,
    cem_iterations: Annotated[int, typer.Option(help="CEM rounds after the seeds (paper: 10)")] = 10,
    cem_samples: Annotated[int, typer.Option(help="CEM candidates per crop per round (paper: 128)")] = 128,
    cem_seeds: Annotated[int, typer.Option(help="antipodal seeds per crop (paper: 256)")] = 256,
    cem_elite_frac: Annotated[float, typer.Option(help="elite fraction refitting the Gaussian (paper: 0.25)")] = 0.25,
    seed_noise_deg: Annotated[float, typer.Option(help="per-axis std of the seeds' rotation noise (deg)")] = 15.0,
    max_approach_deg: Annotated[float, typer.Option(help="approach-angle limit from straight down (deg)")] = 45.0,
    sampler: Annotated[str, typer.Option(help="seed sampler: image_antipodal (the cell's) or normal_pairs")] = "image_antipodal",
    pool: Annotated[int, typer.Option(help="best admissible candidates per object the distinct picks come from "
                                           "(0: every candidate CEM scored)")] = 0,
    distinct_mm: Annotated[float, typer.Option(help="picks closer than this (mm) ...")] = 5.0,
    distinct_deg: Annotated[float, typer.Option(help="... and turned less than this (deg) are one grasp")] = 10.0,
    precision: Annotated[str, typer.Option(help="network precision: fp32 or bf16")] = "fp32",
    workers: Annotated[int, typer.Option(help="worker processes (1: this process)")] = 1,
    threads: Annotated[int, typer.Option(help="torch threads per worker")] = 1,
) -> None:
    """Label the planner's own top picks with a given network (on-policy hard examples, sim/onpolicy.py);
    rerun the same command to resume. Shards in the dataset format, sampler code 9 (planner_pick),
    with the network's q and c of every pick."""
    import logging

    from planners.cem import CEMParams
    from sim.dataset import format_stats, stats
    from sim.onpolicy import OnPolicyConfig, generate_onpolicy

    logging.basicConfig(level=logging.WARNING)
    if not weights.is_file():
        raise typer.BadParameter(f"{weights}: no such checkpoint file", param_hint="--weights")
    try:
        from model.evaluator import GraspEvaluator

        weights_id = GraspEvaluator.from_checkpoint(weights, device="cpu").weights_id
    except Exception as e:  # not a checkpoint torch can read, or not one of our networks
        raise typer.BadParameter(f"{weights}: not a loadable checkpoint ({type(e).__name__}: {e})",
                                 param_hint="--weights") from e

    def bad(e: ValueError) -> typer.BadParameter:
        fields = getattr(e, "fields", None) or [str(e).split(":", 1)[0]]
        hints = [_ONPOLICY_OPTIONS[f] for f in fields if f in _ONPOLICY_OPTIONS]
        return typer.BadParameter(str(e), param_hint=", ".join(hints) or None)

    try:
        if distinct_mm < 0:
            raise ValueError(f"distinct_m: expected >= 0, got {distinct_mm} mm")
        cfg = OnPolicyConfig(weights=str(weights), weights_id=weights_id, split=split, n_scenes=scenes, seed=seed,
                             object_set=object_set, n_objects=(min_objects, max_objects), n_trials=trials,
                             early_stop=early_stop, label=label, picks_per_object=picks_per_object,
                             scene_seeds=scene_seeds,
                             cem=CEMParams(iterations=cem_iterations, samples=cem_samples, elite_frac=cem_elite_frac,
                                           seeds_per_crop=cem_seeds, seed_noise_deg=seed_noise_deg),
                             max_approach_deg=max_approach_deg, sampler=sampler, pool=pool or None,
                             distinct_m=distinct_mm / 1000.0, distinct_deg=distinct_deg, precision=precision)
        generate_onpolicy(cfg, out, workers=workers, threads=threads)
    except ValueError as e:  # ConfigMismatch included: it names the settings that differ
        raise bad(e) from e
    typer.echo(format_stats(stats(out)))


@app.command("stats")
def stats_cmd(
    folder: Annotated[Path, typer.Argument(help="dataset folder")],
    as_json: Annotated[bool, typer.Option("--json", help="machine-readable output")] = False,
) -> None:
    """Counts, positive rate at 0.5, robustness histogram, collision rate, throughput; per sampler
    code its share (and the mix's), collision and positive rate."""
    from sim.dataset import format_stats, stats

    try:
        s = stats(folder)
    except ValueError as e:  # ShardCorrupt included
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1)
    typer.echo(json.dumps(s, indent=1) if as_json else format_stats(s))


@app.command("meshes")
def meshes_cmd(
    objects: Annotated[str, typer.Option(help="object set (pybullet | household | mixed | a folder)")] = "household",
    split: Annotated[Optional[str], typer.Option(help="train | val | test; default: all")] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="also write the rows here")] = None,
) -> None:
    """How far each object's collision geometry lies from the mesh the camera renders, at its scene
    scale (sim.objects.render_mismatch): the cell's fingers hit the one, its camera sees the other."""
    import numpy as np
    from tqdm import tqdm

    from sim.objects import SPLITS, load_object_set, render_mismatch

    if split is not None and split not in SPLITS:
        raise typer.BadParameter(f"expected one of {SPLITS}, got {split!r}", param_hint="--split")
    try:
        oset = load_object_set(objects)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--objects") from e
    rows = []
    for oid in tqdm(oset.usable_ids(split), unit="object", desc="collision vs rendered mesh"):
        try:
            rows.append({"object_id": oid, **{key: round(1e3 * v, 2) for key, v in render_mismatch(oset, oid).items()}})
        except ValueError as e:  # no visual mesh (a primitive shape): nothing to compare
            tqdm.write(f"skipped {oid}: {e}")
    if not rows:
        typer.echo(f"no usable objects in {objects!r} split {split!r}")
        raise typer.Exit(1)
    for key in ("median", "p95", "max"):
        v = np.array([r[key] for r in rows])
        typer.echo(f"per-object {key} mm over {len(rows)} objects: median {np.median(v):.2f}, p90 "
                   f"{np.percentile(v, 90):.2f}, max {v.max():.2f}; objects over 2 mm: {int((v > 2).sum())}")
    if json_out is not None:
        json_out.write_text(json.dumps(rows, indent=1) + "\n")


@app.command("verify")
def verify_cmd(folder: Annotated[Path, typer.Argument(help="dataset folder")]) -> None:
    """Check every shard against the manifest (hash, format, label ranges); exit 1 on any problem."""
    from sim.dataset import verify

    problems = verify(folder)
    for p in problems:
        typer.echo(p, err=True)
    if problems:
        raise typer.Exit(1)
    typer.echo(f"{folder}: ok")


@app.command("agreement")
def agreement_cmd(
    out: Annotated[Path, typer.Option(help="JSON file to write (outcomes go next to it as .npy)")],
    scenes: Annotated[int, typer.Option(help="held-out scenes to sample from")] = 8,
    max_grasps: Annotated[int, typer.Option(help="collision-free grasps to run 25 trials on")] = 200,
    split: Annotated[str, typer.Option(help="object split of the held-out scenes")] = "test",
    seed: Annotated[int, typer.Option(help="scene seed base")] = 12345,
    attach: Annotated[list[Path], typer.Option(help="dataset folder(s) whose manifest records the result")] = [],
) -> None:
    """Measure cheaper labelling rules (early stop, fewer trials) against the full 25-trial protocol."""
    import numpy as np

    from sim.agreement import measure_agreement

    res = measure_agreement(split=split, n_scenes=scenes, seed=seed, max_grasps=max_grasps)
    np.save(out.with_suffix(".npy"), res.pop("outcomes"))
    out.write_text(json.dumps(res, indent=1))
    for folder in attach:
        _attach(folder, res)
    typer.echo(json.dumps(res, indent=1))


@app.command("freeze-agreement")
def freeze_agreement_cmd(
    out: Annotated[Path, typer.Option(help="JSON file to write (outcomes go next to it as .npz)")],
    scenes: Annotated[int, typer.Option(help="cluttered held-out scenes to sample from")] = 6,
    max_grasps: Annotated[int, typer.Option(help="collision-free grasps to label both ways")] = 400,
    trials: Annotated[int, typer.Option(help="perturbation draws per grasp (shared by both labels)")] = 10,
    split: Annotated[str, typer.Option(help="object split of the held-out scenes")] = "test",
    seed: Annotated[int, typer.Option(help="scene seed base")] = 23456,
) -> None:
    """Measure the far-object freeze of the trials (sim/trial.py) against all-dynamic trials, same draws."""
    import numpy as np
    from tqdm import tqdm

    from sim.agreement import measure_freeze_agreement

    if max_grasps < 1 or trials < 1 or scenes < 1:
        raise typer.BadParameter("scenes, max-grasps and trials must be >= 1")
    with tqdm(total=max_grasps, unit="grasp", desc="freeze vs dynamic") as bar:
        res = measure_freeze_agreement(split=split, n_scenes=scenes, seed=seed, max_grasps=max_grasps,
                                       n_trials=trials, progress=lambda i, n: bar.update(i - bar.n))
    np.savez_compressed(out.with_suffix(".npz"), frozen=res.pop("outcomes_frozen"), dynamic=res.pop("outcomes_dynamic"))
    out.write_text(json.dumps(res, indent=1))
    typer.echo(json.dumps(res, indent=1))


@app.command("shortcut-agreement")
def shortcut_agreement_cmd(
    out: Annotated[Path, typer.Option(help="JSON file to write (outcomes go next to it as .npz)")],
    scenes: Annotated[int, typer.Option(help="held-out scenes to sample from")] = 12,
    max_grasps: Annotated[int, typer.Option(help="collision-free grasps to run every variant's 25 trials on")] = 240,
    every: Annotated[int, typer.Option(help="take every k-th collision-free candidate (spreads grasps over scenes)")] = 1,
    split: Annotated[str, typer.Option(help="object split of the held-out scenes")] = "test",
    object_set: Annotated[str, typer.Option(help="object set of the held-out scenes")] = "mixed",
    mix: Annotated[str, typer.Option(help="sampler mix the candidates are drawn with")] = "v2",
    seed: Annotated[int, typer.Option(help="scene seed base")] = 34567,
) -> None:
    """Measure every shortcut of the fast label protocol, alone and combined, against the full
    25-trial protocol on the same perturbation draws (sim/agreement.py ``measure_shortcuts``)."""
    import numpy as np
    from tqdm import tqdm

    from sim.agreement import measure_shortcuts

    if max_grasps < 1 or scenes < 1 or every < 1:
        raise typer.BadParameter("scenes, max-grasps and every must be >= 1")
    with tqdm(total=max_grasps, unit="grasp", desc="shortcuts vs full") as bar:
        try:
            res = measure_shortcuts(split=split, n_scenes=scenes, seed=seed, object_set=object_set, mix=mix,
                                    max_grasps=max_grasps, every=every, progress=lambda i, n: bar.update(i - bar.n))
        except ValueError as e:
            raise typer.BadParameter(str(e)) from e
    outcomes = res.pop("outcomes")
    np.savez_compressed(out.with_suffix(".npz"), samplers=res.pop("samplers"),
                        **{k.replace(" ", "_").replace(".", ""): v for k, v in outcomes.items()})
    out.write_text(json.dumps(res, indent=1))
    typer.echo(json.dumps({k: res[k] for k in ("n_grasps", "rows", "by_sampler")}, indent=1))


@app.command("approach-agreement")
def approach_agreement_cmd(
    objects: Annotated[str, typer.Option(help="object set of the scenes")] = "household",
    split: Annotated[str, typer.Option(help="object split of the scenes")] = "val",
    scenes: Annotated[int, typer.Option(help="fresh scenes to sample from")] = 10,
    mix: Annotated[str, typer.Option(help="sampler mix the candidates are drawn with")] = "v2",
    seed: Annotated[int, typer.Option(help="scene seed base")] = 45678,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="also write the result here")] = None,
) -> None:
    """The dataset's collision label (open hand placed at the grasp) against the cell's (the straight
    approach from the pre-grasp pose): the share of label-free candidates the cell stops
    (sim/agreement.py ``measure_approach_agreement``)."""
    from tqdm import tqdm

    from sim.agreement import measure_approach_agreement

    if scenes < 1:
        raise typer.BadParameter(f"expected >= 1, got {scenes}", param_hint="--scenes")
    with tqdm(total=scenes, unit="scene", desc="label vs cell collision") as bar:
        try:
            res = measure_approach_agreement(split, scenes, seed, objects, mix,
                                             progress=lambda i, n: bar.update(i - bar.n))
        except ValueError as e:
            raise typer.BadParameter(str(e)) from e
    text = json.dumps(res, indent=1)
    if json_out is not None:
        json_out.write_text(text + "\n")
    typer.echo(text)


@app.command("relabel")
def relabel_cmd(
    src: Annotated[Path, typer.Argument(help="dataset folder to read (kept as it is)")],
    dst: Annotated[Path, typer.Argument(help="folder to write the relabelled copy to; rerun to resume")],
    workers: Annotated[int, typer.Option(min=1, help="processes, one shard each")] = 1,
) -> None:
    """A copy of a dataset whose collision label is the cell's: every grasp the label calls free but
    the cell's straight approach from the pre-grasp pose does not reach becomes a collision
    (sim/relabel.py)."""
    from sim.relabel import relabel_approach

    _copy_folder("relabel", relabel_approach, src, dst, workers)


@app.command("resettle")
def resettle_cmd(
    src: Annotated[Path, typer.Argument(help="dataset folder to read (kept as it is)")],
    dst: Annotated[Path, typer.Argument(help="folder to write the re-settled copy to; rerun to resume")],
    workers: Annotated[int, typer.Option(min=1, help="processes, one shard each")] = 1,
) -> None:
    """A copy of a dataset whose scenes are all at rest: a shard whose scene moves more than
    sim.scene.REST_TOL in REST_CHECK_S is generated again with settle 'rest' (same draws), the
    others are copied (sim/resettle.py)."""
    from sim.resettle import resettle

    _copy_folder("resettle", resettle, src, dst, workers, counts=("regenerated",))


def _copy_folder(desc: str, fn, src: Path, dst: Path, workers: int, counts: tuple[str, ...] = ()) -> None:
    """Run a shard-by-shard folder copy (``sim.relabel``, ``sim.resettle``) under a progress bar;
    the extra values of ``fn``'s ``progress(done, todo, ...)`` are shown, named by ``counts``, beside
    tqdm's rate and ETA."""
    from tqdm import tqdm

    with tqdm(unit="shard", desc=desc) as bar:
        def progress(done: int, n: int, *values: int) -> None:
            bar.total = n
            if counts:
                bar.set_postfix(dict(zip(counts, values)))
            bar.update(done - bar.n)

        try:
            res = fn(src, dst, workers=workers, progress=progress)
        except ValueError as e:
            raise typer.BadParameter(str(e)) from e
    typer.echo(json.dumps(res))


def _attach(folder: Path, res: dict) -> None:
    """Record an agreement result in a dataset manifest (do not run while that folder is generating)."""
    import os

    p = folder / "manifest.json"
    man = json.loads(p.read_text())
    man["label_agreement"] = res
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(man, indent=1))
    os.replace(tmp, p)


@app.command("show")
def show_cmd(
    folder: Annotated[Path, typer.Argument(help="dataset folder")],
    scene: Annotated[int, typer.Option(help="scene index")] = 0,
    out: Annotated[Path, typer.Option(help="PNG to write")] = Path("scene.png"),
) -> None:
    """Render a stored scene's cloud with its grasps coloured by robustness (PNG)."""
    from sim.dataset import load_dataset
    from sim.visualize import plot_scene

    try:
        counts = plot_scene(load_dataset(folder), scene, str(out))
    except ValueError as e:
        raise typer.BadParameter(str(e)) from e
    typer.echo(f"{out}: {counts}")
