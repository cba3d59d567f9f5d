"""`equigq replay`: simulated robot-cell episodes against the service (clients/replay/)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="Simulated robot-cell episodes against a service: run, report, check, resend, figure, view.")

#: evaluator label -> model config name served (EQUIGQ_MODEL_NAME); the shipped weights of that
#: config are used when they exist (model/weights/<name>.pt), else the service announces random init.
EVALUATORS = {"equigqnet": "equigqnet", "early_fusion_c": "early_fusion_c", "pointnetgpd_light": "pointnetgpd_light",
              "pointnetgpd_published": "pointnetgpd_published", "late_fusion": "graspgen",
              "pointnetgpd": "pointnetgpd_light"}  # the light model's label before the published one existed


#: --admissibility values -> the PlanRequest.admissibility switches (service/README.md)
ADMISSIBILITY = {"all": None, "none": {"table": False, "free_space": False, "unseen": False},
                 "table": {"table": True, "free_space": False, "unseen": False},
                 "free_space": {"table": False, "free_space": True, "unseen": False}}


def _client_timeout(job_budget: float | None):
    """The SDK's default timeout, or one that outlasts a raised job budget: the server answers 504
    when the budget runs out, so the client must not give up first."""
    if not job_budget:
        from clients._base import DEFAULT_TIMEOUT

        return DEFAULT_TIMEOUT
    import httpx

    return httpx.Timeout(float(job_budget) + 60.0, connect=5.0)


def _planner(method: str, iterations: int | None, samples: int | None, seeds: int | None,
             admissibility: str = "all", sampler: str | None = None, finger_margin: float | None = None,
             stop_patience: int | None = None, stop_min_gain: float | None = None, reselect_top: int | None = None,
             unseen_approach: bool | None = None, unseen_dilation: int | None = None):
    from clients.replay import PlannerConfig

    cem = {k: v for k, v in (("iterations", iterations), ("samples", samples), ("seeds_per_crop", seeds),
                             ("stop_patience", stop_patience), ("stop_min_gain", stop_min_gain),
                             ("reselect_top", reselect_top))
           if v is not None}
    adm = ADMISSIBILITY[admissibility]
    if finger_margin is not None:
        adm = {**(adm or {}), "finger_margin_m": float(finger_margin)}
    if unseen_approach is not None:
        adm = {**(adm or {}), "unseen_approach": bool(unseen_approach)}
    if unseen_dilation is not None:
        adm = {**(adm or {}), "unseen_dilation_px": int(unseen_dilation)}
    return PlannerConfig(method=method, cem=cem or None, admissibility=adm, sampler=sampler)


@app.command("run")
def run(
    setting: str = typer.Option("both", help="isolated | cluttered | both"),
    evaluator: list[str] = typer.Option(["equigqnet"], help=f"repeatable; one of {sorted(EVALUATORS)} "
                                        "(ignored with --url: the server's model is evaluated)"),
    planner: list[str] = typer.Option(["cem"], help="repeatable: cem | rank"),
    url: Optional[str] = typer.Option(None, help="service to evaluate; default: start one per evaluator on a "
                                      "free loopback port"),
    weights: Optional[Path] = typer.Option(None, help="checkpoint for the local server (one evaluator)"),
    objects: str = typer.Option("pybullet", help="object set: pybullet | household | mixed | household-collision (household rendered as its "
                         "collision pieces: a diagnostic cell) or a folder of .obj/.stl meshes"),
    split: str = typer.Option("test", help="test | val | train | all (all: a mesh folder held out as a whole)"),
    n_objects: int = typer.Option(20, min=1, help="isolated: test objects"),
    poses: int = typer.Option(5, min=1, help="isolated: random poses per object (one grasp each)"),
    scenes: int = typer.Option(20, min=0, help="cluttered: scenes"),
    objects_per_scene: int = typer.Option(5, min=1, help="cluttered: objects dropped per scene (paper: 5)"),
    cem_iterations: Optional[int] = typer.Option(None, help="default: the server's (paper: 10)"),
    cem_samples: Optional[int] = typer.Option(None, help="default: the server's (paper: 128)"),
    cem_seeds: Optional[int] = typer.Option(None, help="seeds per crop (rank: candidates); default 256"),
    cem_stop_patience: Optional[int] = typer.Option(None, min=0, help="CEM early stop: rounds without a gain in a "
                                                    "crop's best score before it stops (default: the server's, 0 = off)"),
    cem_stop_min_gain: Optional[float] = typer.Option(None, min=0.0, max=0.99, help="CEM early stop: the gain that "
                                                      "counts (default: the server's, 0)"),
    cem_reselect_top: Optional[int] = typer.Option(None, min=0, help="robust final pick: candidates per crop "
                                                   "re-scored under the label protocol's pose noise (default: the "
                                                   "server's, 0 = off)"),
    admissibility: str = typer.Option("all", help="scene tests: all (server default) | none (the paper's planner) "
                                      "| table | free_space"),
    sampler: Optional[str] = typer.Option(None, help="seed sampler: image_antipodal (server default) | normal_pairs"),
    finger_margin: Optional[float] = typer.Option(None, min=0.0, max=0.01, help="admissibility.finger_margin_m (m); "
                                                  "default: the server's"),
    unseen_approach: Optional[bool] = typer.Option(None, "--unseen-approach/--no-unseen-approach",
                                                   help="admissibility.unseen_approach; default: the server's"),
    unseen_dilation: Optional[int] = typer.Option(None, "--unseen-dilation", min=0, max=5,
                                                  help="admissibility.unseen_dilation_px; default: the server's"),
    plane: str = typer.Option("table", help="table: send the cell's table plane z = 0 with each cloud; none: let "
                              "the server fit it or fall back"),
    viewpoint: bool = typer.Option(True, help="send the camera's position with each cloud (admissibility `unseen`: "
                                   "fingers only in space the camera saw); --no-viewpoint: the server cannot tell"),
    approach_stop: str = typer.Option("contact", help="what stops the hand's approach (a collision): contact (the "
                                      "protocol: any contact point Bullet reports) | force (a contact that pushes); "
                                      "sim.trial.APPROACH_STOPS, clients/replay/RESULTS.md T"),
    settle: str = typer.Option("rest", help="how the suite's scenes are settled (sim.scene.SETTLES): rest (the "
                               "protocol since RESULTS V: damped until they stay put) | v1 (every suite before "
                               "2026-12-24: every body below 20 mm/s, or 1.5 s; RESULTS U)"),
    random_init: bool = typer.Option(False, help="serve a seeded random-init model (the planner-only baseline)"),
    seed: int = typer.Option(0, help="suite seed: which objects, poses and scenes"),
    out: Path = typer.Option(Path("runs/replay"), help="logs go to OUT/<evaluator>/<planner>/; report to OUT"),
    clouds: bool = typer.Option(True, help="store every cloud in the logs (resend then needs no re-render)"),
    torch_threads: Optional[int] = typer.Option(None, help="EQUIGQ_TORCH_THREADS of the local server"),
    server_nice: int = typer.Option(0, help="nice level of the local server process"),
    job_budget: Optional[float] = typer.Option(None, min=1.0, help="EQUIGQ_JOB_TIME_BUDGET_S of the local server "
                                               "(s; default: the server's, 120) and the client's read timeout "
                                               "(+60 s): re-encoders such as early_fusion_c plan longer than that"),
    precision: Optional[str] = typer.Option(None, help="EQUIGQ_PRECISION of the local server: auto | fp32 | bf16 "
                                            "(default: the server's, auto); the log records what it served"),
    api_key: Optional[str] = typer.Option(None, envvar="EQUIGQ_API_KEY", help="X-API-Key for --url"),
    viewer: bool = typer.Option(False, help="also write each episode's viewer page next to its log "
                                "(<episode>.html; see `equigq replay view`)"),
) -> None:
    """Run the isolated and/or cluttered suites; finished episodes (their log exists) are skipped,
    so an interrupted run resumes. Writes OUT/report.md, OUT/report.json and OUT/episode.png."""
    import contextlib
    import time
    from types import SimpleNamespace

    from clients import GraspClient
    from clients.replay import EpisodeConfig
    from clients.replay.episode import TABLE_PLANE
    from clients.replay.server import local_server
    from clients.replay.suite import cluttered_episodes, isolated_episodes, run_suite

    if admissibility not in ADMISSIBILITY:
        raise typer.BadParameter(f"expected one of {sorted(ADMISSIBILITY)}", param_hint="--admissibility")
    from clients.replay.episode import APPROACH_STOPS, SCENE_SETTLES

    if approach_stop not in APPROACH_STOPS:
        raise typer.BadParameter(f"expected one of {APPROACH_STOPS}", param_hint="--approach-stop")
    if settle not in SCENE_SETTLES:
        raise typer.BadParameter(f"expected one of {SCENE_SETTLES}", param_hint="--settle")
    if sampler not in (None, "image_antipodal", "normal_pairs"):
        raise typer.BadParameter("expected image_antipodal or normal_pairs", param_hint="--sampler")
    if plane not in ("table", "none"):
        raise typer.BadParameter("expected table or none", param_hint="--plane")
    if split not in ("test", "val", "train", "all"):
        raise typer.BadParameter("expected test, val, train or all", param_hint="--split")
    if precision not in (None, "auto", "fp32", "bf16"):
        raise typer.BadParameter("expected auto, fp32 or bf16", param_hint="--precision")
    if setting not in ("isolated", "cluttered", "both"):
        raise typer.BadParameter("expected isolated, cluttered or both", param_hint="--setting")
    for e in evaluator:
        if e not in EVALUATORS:
            raise typer.BadParameter(f"unknown evaluator {e!r}; choose from {sorted(EVALUATORS)}",
                                     param_hint="--evaluator")
    episodes = []
    if setting in ("isolated", "both"):
        episodes += isolated_episodes(n_objects, poses, seed, objects, split, settle)
    if setting in ("cluttered", "both") and scenes:
        episodes += cluttered_episodes(scenes, objects_per_scene, seed, objects, split, settle)
    for ev in (evaluator if url is None else [None]):
        if url is None:
            env = {"EQUIGQ_MODEL_NAME": EVALUATORS[ev], "EQUIGQ_WARMUP": "true"}
            if weights is not None:
                env["EQUIGQ_WEIGHTS"] = str(weights.resolve())
            if torch_threads:
                env["EQUIGQ_TORCH_THREADS"] = str(torch_threads)
            if random_init:
                env["EQUIGQ_RANDOM_INIT"] = "true"
            if precision:
                env["EQUIGQ_PRECISION"] = precision
            if job_budget:
                env["EQUIGQ_JOB_TIME_BUDGET_S"] = repr(float(job_budget))
            ctx = local_server(env, nice=server_nice, log_dir=out / "server-logs")
        else:
            ctx = contextlib.nullcontext(SimpleNamespace(url=url))
        with ctx as srv, GraspClient(srv.url, api_key=api_key, timeout=_client_timeout(job_budget)) as client:
            info = client.info()
            label = ev or info.name
            served = (info.precision or {}).get("precision", "unknown")
            typer.echo(f"{label}: {srv.url} serves {info.name} (weights {info.weights_id}, {served}"
                       f"{', RANDOM INIT' if info.random_init else ''})")
            for method in planner:
                pcfg = _planner(method, cem_iterations, cem_samples, cem_seeds, admissibility, sampler, finger_margin,
                                cem_stop_patience, cem_stop_min_gain, cem_reselect_top, unseen_approach,
                                unseen_dilation)
                folder = out / label / method
                t0, n = time.perf_counter(), 0

                def show(rec, label=label, method=method):
                    a = rec["attempts"]
                    typer.echo(f"  {label}/{method} {rec['episode']}: {rec['successes']}/{rec['n_attempts']} "
                               f"ok, removed {rec['removed']}/{rec['initial_objects']}, end {rec['end']}, "
                               f"plan {sum(x['time']['encode_s'] + x['time']['plan_s'] for x in a):.1f} s, "
                               f"episode {rec['wall_s']['episode']:.1f} s")

                for rec in run_suite(client, episodes, lambda kind: EpisodeConfig(kind, pcfg, store_clouds=clouds,
                                                                         plane=TABLE_PLANE if plane == "table" else None,
                                                                         viewpoint=viewpoint,
                                                                         approach_stop=approach_stop,
                                                                         scene_settle=settle),
                                   folder, on_episode=show, extra={"evaluator": label}):
                    n += 1
                    page = folder / f"{rec['episode']}.html"  # next to run_suite's <episode>.msgpack
                    if viewer and rec["attempts"] and not page.exists():
                        from clients.replay.view import write_episode_page

                        write_episode_page(rec, page)
                typer.echo(f"  {label}/{method}: {n} episodes in {time.perf_counter() - t0:.0f} s")
    _report(out)


def _report(out: Path) -> None:
    from clients.replay.figure import plot_attempt
    from clients.replay.report import load_logs, to_markdown, write_report

    logs = load_logs([out])
    if not logs:
        typer.echo(f"no logs under {out}")
        return
    rows = write_report(logs, out)
    typer.echo(to_markdown(rows))
    # A cluttered attempt with a grasp and a stored cloud, preferring a success: the README picture.
    cands = [(lg, i) for lg in logs for i, a in enumerate(lg["attempts"])
             if a.get("grasp") is not None and "points" in a["encode"]["request"]]
    cands.sort(key=lambda c: (c[0]["kind"] != "cluttered", c[0]["attempts"][c[1]]["outcome"] != "success"))
    if cands:
        typer.echo(f"figure: {plot_attempt(cands[0][0], cands[0][1], out / 'episode.png')}")


@app.command("report")
def report(out: Path = typer.Argument(Path("runs/replay"), help="folder of logs (searched recursively)")) -> None:
    """Rebuild OUT/report.md, report.json and episode.png from the logs."""
    _report(out)


def _labelled_logs(item: str) -> tuple[str, list]:
    """``LABEL=FOLDER`` -> (label, the logs below the folder)."""
    if "=" not in item:
        raise typer.BadParameter(f"expected LABEL=FOLDER, got {item!r}", param_hint="RUNS")
    label, folder = item.split("=", 1)
    return label, _folder_logs(folder)


def _folder_logs(folder: str) -> list:
    """The logs below ``folder`` (a RUNS argument's FOLDER), or a 2 naming it."""
    from clients.replay.report import load_logs

    if not Path(folder).is_dir():
        raise typer.BadParameter(f"{folder} is not a folder", param_hint="RUNS")
    return load_logs([Path(folder)])


def _paired_picks(ref: str, others: list[str], json_out: Optional[Path], n_trials: int, workers: int) -> None:
    import json

    from clients.replay.select import labelled_picks, pick_difference_rounds, pick_score

    def rounds(item: str) -> tuple[str, list[tuple[list, list]]]:
        if "=" not in item:
            raise typer.BadParameter(f"expected LABEL=FOLDER[+FOLDER...], got {item!r}", param_hint="RUNS")
        label, folders = item.split("=", 1)
        out = []
        for f in folders.split("+"):
            logs = _folder_logs(f)
            if not logs:
                raise typer.BadParameter(f"{f} holds no episode logs", param_hint="RUNS")
            out.append((logs, labelled_picks(logs, Path(f), n_trials, workers)))
        return label, out

    def score(rs: list[tuple[list, list]]) -> float:  # the mean of the rounds' pick scores
        return sum(pick_score(*r)["score"] for r in rs) / len(rs)

    ref_label, ref_rounds = rounds(ref)
    ref_score = score(ref_rounds)
    rows, lines = {}, ["| A − B | rounds | pick score % A (B) | A − B ± paired SE (pp) | A not below B by > 1 SE |",
                       "|---|---|---|---|---|"]
    for item in others:
        label, other_rounds = rounds(item)
        try:
            d, se = pick_difference_rounds(ref_rounds, other_rounds)
        except ValueError as e:  # another number of rounds, or rounds of different suites
            raise typer.BadParameter(f"{label}: {e}", param_hint="RUNS") from e
        r = rows[label] = {"reference": ref_label, "rounds": len(ref_rounds), "pick_score": ref_score,
                           "other_pick_score": score(other_rounds), "diff": d, "se": se, "not_below": d >= -se}
        lines.append(f"| {ref_label} − {label} | {len(ref_rounds)} | {100 * ref_score:.1f} "
                     f"({100 * r['other_pick_score']:.1f}) | {100 * d:+.1f} ± {100 * se:.1f} | "
                     f"{'yes' if r['not_below'] else 'no'} |")
    typer.echo("\n".join(lines))
    if json_out is not None:
        json_out.write_text(json.dumps(rows, indent=1) + "\n")


@app.command("compare")
def compare(runs: list[str] = typer.Argument(..., help="LABEL=FOLDER pairs, one per run (e.g. one planner change each)")) -> None:
    """One table line per run folder: isolated and cluttered GSR, DR, outcome breakdown, planning time."""
    from clients.replay.report import compare_markdown, summarise

    labelled = []
    for item in runs:
        label, logs = _labelled_logs(item)
        by_setting: dict[str, list] = {}
        for lg in logs:
            by_setting.setdefault(lg["kind"], []).append(lg)
        labelled.append((label, [summarise(g) for g in by_setting.values()]))
    typer.echo(compare_markdown(labelled))


@app.command("paired")
def paired(ref: str = typer.Argument(..., help="LABEL=FOLDER of the reference evaluator (e.g. equigqnet); with "
                                     "--picks, LABEL=FOLDER+FOLDER... for several rounds (independent suites)"),
           others: list[str] = typer.Argument(..., help="LABEL=FOLDER of each evaluator compared with it (the same "
                                              "rounds in the same order with --picks)"),
           json_out: Optional[Path] = typer.Option(None, "--json", help="also write the rows here"),
           picks: bool = typer.Option(False, "--picks", help="compare pick scores instead of cell outcomes: each "
                                      "executed pick's label robustness (clients.replay.select.pick_score), "
                                      "labelled where FOLDER/pick-labels.json lacks it"),
           label_trials: int = typer.Option(25, min=1, help="--picks: physics trials per labelled pick (paper 25)"),
           label_workers: int = typer.Option(1, min=1, help="--picks: labelling processes")) -> None:
    """Paired comparison on the same scenes: each evaluator's GSR (and DR) minus the reference's,
    with the paired cluster-bootstrap SE, and whether the reference is within one SE of it.
    --picks: the reference's pick score minus each other's, over its rounds, the same way."""
    import json

    from clients.replay.report import paired_markdown, paired_rows

    if picks:
        _paired_picks(ref, others, json_out, label_trials, label_workers)
        return
    ref_label, ref_logs = _labelled_logs(ref)
    # rows are "reference minus other": the issue asks whether the reference is below another
    labelled = [(lab, paired_rows(logs, ref_logs)) for lab, logs in map(_labelled_logs, others)]
    typer.echo(paired_markdown([(f"{ref_label} − {lab}", rows) for lab, rows in labelled]))
    if json_out is not None:
        json_out.write_text(json.dumps({lab: rows for lab, rows in labelled}, indent=1) + "\n")


@app.command("check")
def check(logs: list[Path] = typer.Argument(..., exists=True, help="log files or folders")) -> None:
    """Replay logged episodes without a server: rebuild each scene, execute the logged grasps and
    check that every cloud and outcome comes out the same. Exit code 1 on any difference."""
    from clients.replay import replay_episode
    from clients.replay.report import load_logs

    bad = 0
    for lg in load_logs(logs):
        rows = replay_episode(lg, strict=False)
        ok = all(r["cloud_match"] and r["logged"] == r["replayed"] and r.get("lifted_match", True) for r in rows)
        bad += not ok
        typer.echo(f"{lg['episode']}: {'same' if ok else 'DIFFERS'} "
                   f"({', '.join(r['replayed'] for r in rows) or 'no attempts'})")
    raise typer.Exit(1 if bad else 0)


@app.command("rejudge")
def rejudge(src: Path = typer.Argument(..., exists=True, file_okay=False, help="folder of isolated logs"),
            out: Path = typer.Option(..., help="where the rejudged logs go (same relative paths)"),
            approach_stop: str = typer.Option("force", help="contact | force (sim.trial.APPROACH_STOPS)")) -> None:
    """Execute each isolated log's grasp again with another approach-stop rule, without a server
    (the plan does not depend on the rule), and write the logs as that run would have; then
    `equigq replay report OUT` or `replay paired`. Cluttered logs are skipped and counted: their
    later scenes depend on the earlier outcomes, so they must be run again."""
    from tqdm import tqdm

    from clients.replay import load_log, save_log
    from clients.replay.episode import APPROACH_STOPS, rejudge_episode

    if approach_stop not in APPROACH_STOPS:
        raise typer.BadParameter(f"expected one of {APPROACH_STOPS}", param_hint="--approach-stop")
    files = sorted(src.rglob("*.msgpack"))
    changed, skipped, done = 0, 0, 0
    for f in tqdm(files, desc="rejudge", unit="episode"):
        dst = out / f.relative_to(src)
        if dst.exists():  # resumable
            continue
        log = load_log(f)
        if log["kind"] != "isolated":
            skipped += 1
            continue
        new = rejudge_episode(log, approach_stop)
        changed += [a["outcome"] for a in new["attempts"]] != [a["outcome"] for a in log["attempts"]]
        done += 1
        save_log(new, dst)
    if not done and not any(out.rglob("*.msgpack")):
        raise typer.BadParameter(f"no isolated logs under {src}", param_hint="SRC")
    typer.echo(f"{done} isolated logs rejudged with {approach_stop!r}, {changed} outcomes changed; {skipped} "
               f"cluttered logs skipped (run them again with --approach-stop); written under {out}")
    _report(out)


@app.command("pack")
def pack(src: Path = typer.Argument(..., exists=True, file_okay=False, help="folder of replay logs (an --out of run)"),
         dst: Path = typer.Argument(..., help="where the copies go (same relative paths)")) -> None:
    """Copy every log under SRC to DST without its stored clouds (``without_clouds``): small enough
    to commit, and every tool that needs a cloud re-renders it from the spec and checks its digest."""
    from clients.replay.episode import pack_logs

    try:
        n = pack_logs(src, dst)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="dst" if str(e).startswith("dst") else "src")
    typer.echo(f"{n} logs -> {dst}")


@app.command("drift")
def drift(logs: list[Path] = typer.Argument(..., exists=True, help="replay logs or folders of them"),
          seconds: float = typer.Option(0.25, min=0.01, max=10.0, help="physics time (default: the 5 cm approach)"),
          json_out: Optional[Path] = typer.Option(None, "--json", help="also write the rows here")) -> None:
    """How far each episode's objects move from their stored poses in SECONDS of physics with
    nothing touching them (``sim.scene.scene_drift``), against the first attempt's outcome: a
    scene that is not at rest moves under the hand the planner aimed from the cloud."""
    import json
    from collections import Counter

    from tqdm import tqdm

    from clients.replay.report import load_logs
    from sim.scene import SceneSpec, scene_drift

    rows = []
    for lg in tqdm(load_logs(logs), desc="drift", unit="episode"):
        d = scene_drift(SceneSpec.from_dict(lg["spec"]), seconds)
        first = lg["attempts"][0]["outcome"] if lg["attempts"] else "none"
        rows.append({"episode": lg["episode"], "kind": lg["kind"], "drift_mm": round(1e3 * float(d.max(initial=0.0)), 2),
                     "first_outcome": first})
    bins = [("≤ 0.1 mm", -1.0, 0.1), ("0.1–0.5 mm", 0.1, 0.5), ("0.5–1 mm", 0.5, 1.0), ("> 1 mm", 1.0, float("inf"))]
    names = sorted({r["first_outcome"] for r in rows})
    typer.echo(f"| largest drift in {seconds:g} s | episodes | " + " | ".join(names) + " |")
    typer.echo("|---|---|" + "---|" * len(names))
    for label, lo, hi in bins:
        sel = [r for r in rows if lo < r["drift_mm"] <= hi]
        c = Counter(r["first_outcome"] for r in sel)
        typer.echo(f"| {label} | {len(sel)} | " + " | ".join(str(c[n]) for n in names) + " |")
    if json_out is not None:
        json_out.write_text(json.dumps({"seconds": seconds, "rows": rows}, indent=1) + "\n")


@app.command("resend")
def resend(log: Path = typer.Argument(..., exists=True, dir_okay=False, help="one log file"),
           url: str = typer.Option(..., help="the other server"),
           api_key: Optional[str] = typer.Option(None, envvar="EQUIGQ_API_KEY")) -> None:
    """Send a logged episode's requests to another server and compare its best grasps with the
    logged ones (the logged grasps are still executed, so every request sees the logged scene)."""
    from clients import GraspClient
    from clients.replay import load_log, resend_episode

    with GraspClient(url, api_key=api_key) as c:
        for r in resend_episode(load_log(log), c):
            typer.echo("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()))


@app.command("label")
def label(logs: list[Path] = typer.Argument(..., exists=True, help="log files or folders"),
          protocol: str = typer.Option("fast", help="sim.trial.PROTOCOLS: the labelling the training data used "
                                                    "(data v2 train: fast)"),
          trials: int = typer.Option(25, min=1, help="perturbed trials per grasp (paper 25)"),
          seed: int = typer.Option(0, help="seed of the trials' perturbations"),
          kind: Optional[str] = typer.Option(None, help="only isolated or cluttered episodes"),
          json_out: Optional[Path] = typer.Option(None, "--json", help="also write every attempt's row here")) -> None:
    """Label every executed pick with the dataset's protocol in the exact scene of its attempt
    (clients/replay/label.py): does a failure in the cell have a label the network should have
    known, or do the cell and the training labels disagree?"""
    import json

    from clients.replay.label import label_attempts, label_markdown, label_summary
    from clients.replay.report import load_logs
    from sim.trial import PROTOCOLS

    if protocol not in PROTOCOLS:
        raise typer.BadParameter(f"expected one of {sorted(PROTOCOLS)}, got {protocol!r}", param_hint="--protocol")
    if kind not in (None, "isolated", "cluttered"):
        raise typer.BadParameter(f"expected isolated or cluttered, got {kind!r}", param_hint="--kind")
    rows = []
    for lg in load_logs(logs):
        if kind is None or lg["config"]["kind"] == kind:
            new = label_attempts(lg, protocol=protocol, n_trials=trials, seed=seed)
            for r in new:
                typer.echo(f"{r['episode']} #{r['attempt']}: cell {r['outcome']}, label q {r['label_q']:.2f}"
                           f"{' (collision)' if r['label_collision'] else ''}, network q {r['net_q']:.2f}")
            rows += new
    typer.echo(label_markdown(label_summary(rows)))
    if json_out is not None:
        json_out.write_text(json.dumps(rows, indent=1) + "\n")


@app.command("contacts")
def contacts(logs: list[Path] = typer.Argument(..., exists=True, help="replay logs or folders of them"),
             kind: Optional[str] = typer.Option(None, help="only isolated or cluttered episodes"),
             margins: str = typer.Option("0,2,4,6,8", help="finger margins to count the observed points for (mm)"),
             json_out: Optional[Path] = typer.Option(None, "--json", help="also write the rows here")) -> None:
    """For each collision: which link hit what, at the grasp pose or only on the approach, and how
    close the camera's nearest point was; then, per outcome, the share of picks each finger margin
    would have rejected (clients/replay/contacts.py). Choose a margin on val logs, not test logs."""
    import json

    from clients.replay.contacts import hand_contacts, margin_counts, margin_markdown
    from clients.replay.report import load_logs

    if kind not in (None, "isolated", "cluttered"):
        raise typer.BadParameter(f"expected isolated or cluttered, got {kind!r}", param_hint="--kind")
    try:
        mm = [float(x) / 1e3 for x in margins.split(",") if x.strip()]
    except ValueError as e:
        raise typer.BadParameter(f"expected comma-separated millimetres, got {margins!r}", param_hint="--margins") from e
    if not mm or any(not (0 <= m <= 0.01) for m in mm):
        raise typer.BadParameter(f"expected millimetres in [0, 10], got {margins!r}", param_hint="--margins")
    sel = [lg for lg in load_logs(logs) if kind is None or lg["config"]["kind"] == kind]
    rows = hand_contacts(sel)
    for r in rows:
        typer.echo(f"{r['episode']} #{r['attempt']}: {'in collision at the grasp' if r['at_grasp'] else 'approach only'}, "
                   f"stopped {r['stopped_mm']} mm before it, hits {r['hits']}, nearest observed point {r['seen_mm']} mm, "
                   f"contact distance {r['gap_mm']} mm, to the rendered mesh {r['visual_mm']} mm; going on: "
                   f"force {r['force_n']} N, moved {r['moved_mm']} mm, then {r['then']}")
    at = sum(r["at_grasp"] for r in rows)
    typer.echo(f"{len(rows)} collisions: {at} in collision at the grasp pose, {len(rows) - at} on the approach only")
    went = [r for r in rows if r["force_n"] is not None]
    typer.echo(f"of the {len(went)} stopped on the approach: {sum(r['force_n'] == 0 for r in went)} on contact points "
               f"without force (the force rule passes them), {sum(r['then'] == 'success' for r in went)} lift if the "
               "hand goes on")
    counts = margin_counts(sel, mm)
    typer.echo(margin_markdown(counts, mm))
    if json_out is not None:
        json_out.write_text(json.dumps({"collisions": rows, "margins_m": mm,
                                        "counts": {k: v.tolist() for k, v in counts.items()}}, indent=1) + "\n")


@app.command("figure")
def figure(log: Path = typer.Argument(..., exists=True, dir_okay=False), attempt: int = typer.Option(0),
           out: Path = typer.Option(Path("episode.png"))) -> None:
    """PNG of one attempt: cloud, crop centres, executed grasp."""
    from clients.replay import load_log
    from clients.replay.figure import plot_attempt

    typer.echo(plot_attempt(load_log(log), attempt, out))


@app.command("view")
def view(
    log: Path = typer.Argument(..., exists=True, metavar="LOG_OR_DIR", help="a log file, or a folder of logs (searched recursively)"),
    episode: Optional[str] = typer.Option(None, help="which log of a folder: its index in sorted path order "
                                          "(0-based) or its episode id; default: the only one, or every one "
                                          "(a page next to each log)"),
    attempt: int = typer.Option(0, help="the attempt shown first (0-based); the page steps through all of them"),
    out: Optional[Path] = typer.Option(None, help="the HTML file (one episode); default: <log>.html next to the log"),
) -> None:
    """The session viewer's page for a logged episode: each attempt's cloud (the voxel copy the
    session held, coloured by instance), crop spheres, the plan's grasps coloured by score with
    the executed (best) one highlighted, and the outcome. Self-contained HTML, opens offline."""
    from clients.replay.episode import load_log
    from clients.replay.view import write_episode_page

    if not log.exists():
        raise typer.BadParameter(f"{log} does not exist", param_hint="LOG_OR_DIR")
    files = sorted(log.rglob("*.msgpack")) if log.is_dir() else [log]
    if not files:
        raise typer.BadParameter(f"no *.msgpack episode logs under {log}", param_hint="LOG_OR_DIR")
    if episode is not None:
        if episode.lstrip("-").isdigit():
            k = int(episode)
            if not 0 <= k < len(files):
                raise typer.BadParameter(f"no episode {k}: {log} holds {len(files)} episode log(s), "
                                         f"indices 0..{len(files) - 1}", param_hint="--episode")
            files = [files[k]]
        else:
            match = [f for f in files if f.stem == episode]
            if not match:
                raise typer.BadParameter(f"no episode {episode!r} under {log} (ids are the log names, e.g. "
                                         f"{files[0].stem!r})", param_hint="--episode")
            files = match[:1]
    if out is not None and len(files) > 1:
        raise typer.BadParameter(f"{log} holds {len(files)} episodes: pick one with --episode, or leave --out out "
                                 "for a page next to each log", param_hint="--out")
    for f in files:
        try:
            lg = load_log(f)
        except ValueError as e:
            raise typer.BadParameter(str(e), param_hint="LOG_OR_DIR")
        n = len(lg["attempts"])
        if n == 0:
            if len(files) == 1:
                raise typer.BadParameter(f"episode {lg['episode']} has no attempts (end {lg['end']!r}): nothing to show",
                                         param_hint="--episode")
            continue
        if not 0 <= attempt < n:
            if len(files) == 1:
                raise typer.BadParameter(f"episode {lg['episode']} has {n} attempt(s), indices 0..{n - 1}",
                                         param_hint="--attempt")
        page = write_episode_page(lg, out or f.with_suffix(".html"), attempt=min(max(attempt, 0), n - 1))
        typer.echo(f"{lg['episode']}: {n} attempt(s) -> {page}")


@app.command("select")
def select(
    run: Path = typer.Argument(..., help="training run folder (candidates/step-*.pt, metrics.jsonl)"),
    candidate: list[Path] = typer.Option([], help="repeatable: checkpoints to compare instead of the run's candidates"),
    every: int = typer.Option(1, min=1, help="play every k-th candidate (and always the last)"),
    n_objects: int = typer.Option(20, min=0, help="isolated: validation objects"),
    poses: int = typer.Option(2, min=1, help="isolated: poses per object"),
    scenes: int = typer.Option(8, min=0, help="cluttered: scenes of 5 objects"),
    objects: str = typer.Option("mixed", help="object set (its val split is used; never test)"),
    split: str = typer.Option("val", help="val | train (test is refused)"),
    seed: int = typer.Option(0, help="suite seed"),
    finalists: int = typer.Option(3, min=0, help="the best N of the first round also play a second suite "
                                                  "(--final-seed); the best mean of both wins (0: one round)"),
    final_seed: int = typer.Option(1, help="seed of the finalists' suite (must differ from --seed)"),
    out: Optional[Path] = typer.Option(None, help="logs and selection.json; default RUN/selection"),
    copy: bool = typer.Option(True, help="copy the winner to RUN/selected.pt"),
    torch_threads: int = typer.Option(1, help="EQUIGQ_TORCH_THREADS of each candidate's server"),
    server_nice: int = typer.Option(0, help="nice level of the servers"),
    job_budget: Optional[float] = typer.Option(None, min=1.0, help="EQUIGQ_JOB_TIME_BUDGET_S of the servers (s; "
                                               "default: the server's, 120) and the client's read timeout (+60 s)"),
    viewpoint: bool = typer.Option(True, help="send the camera's position (admissibility `unseen`); "
                                   "--no-viewpoint: as selections before 2026-12-20 were played"),
    settle: str = typer.Option("rest", help="how the suites' scenes are settled (sim.scene.SETTLES): rest (the "
                               "protocol since RESULTS V) or v1 (every selection before 2026-12-24)"),
    rank: str = typer.Option("cell", help="cell: the finalists' mean GSR decides; picks: their mean pick score "
                             "(each executed pick's 25-trial label robustness; ~15 min of a core per finalist "
                             "and round; clients/replay/select.py)"),
    label_trials: int = typer.Option(25, min=1, help="--rank picks: label trials per pick (the paper's 25)"),
    label_workers: int = typer.Option(1, min=1, help="--rank picks: labelling processes"),
) -> None:
    """Checkpoint selection by the cell (clients/replay/select.py): every candidate plays the same
    seeded validation suite with the default planner; the best GSR wins (val AUROC shown beside)."""
    from clients import GraspClient
    from clients.replay import EpisodeConfig, PlannerConfig
    from clients.replay.episode import TABLE_PLANE
    from clients.replay.select import RANKS, SelectionSuite, candidate_checkpoints, labelled_picks, select_checkpoint
    from clients.replay.server import local_server
    from clients.replay.suite import run_suite, skipped_marker

    try:
        suite = SelectionSuite(n_objects=n_objects, poses=poses, scenes=scenes, object_set=objects, split=split,
                               seed=seed, settle=settle)
        final_suite = SelectionSuite(n_objects=n_objects, poses=poses, scenes=scenes, object_set=objects,
                                     split=split, seed=final_seed, settle=settle) if finalists else None
        cands = list(candidate) or candidate_checkpoints(run)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from e
    if finalists and final_seed == seed:
        raise typer.BadParameter(f"must differ from --seed ({seed}): the finalists would replay the same episodes",
                                 param_hint="--final-seed")
    if rank not in RANKS:
        raise typer.BadParameter(f"expected one of {', '.join(RANKS)}, got {rank!r}", param_hint="--rank")
    # the labelling's progress (episodes, attempts/s, ETA) and each candidate's score as it lands
    import logging

    logging.basicConfig(format="%(asctime)s %(message)s")
    logging.getLogger("equigq.replay").setLevel(logging.INFO)
    if not candidate and every > 1:
        cands = cands[::-1][::every][::-1]  # keeps the last one
    out = out or run / "selection"

    def play(ck: Path, episodes, folder: Path) -> list[dict]:
        env = {"EQUIGQ_WEIGHTS": str(ck.resolve()), "EQUIGQ_WARMUP": "true", "EQUIGQ_TORCH_THREADS": str(torch_threads)}
        if job_budget:
            env["EQUIGQ_JOB_TIME_BUDGET_S"] = repr(float(job_budget))
        done = [folder / f"{e.episode_id}.msgpack" for e in episodes]
        if all(p.exists() or skipped_marker(p).exists() for p in done):  # resumed selection: no server needed
            from clients.replay.episode import load_log

            return [load_log(p) for p in done if p.exists()]
        with (local_server(env, nice=server_nice, log_dir=out / "server-logs") as srv,
              GraspClient(srv.url, timeout=_client_timeout(job_budget)) as client):
            cfg = lambda kind: EpisodeConfig(kind, PlannerConfig(method="cem"), store_clouds=False, plane=TABLE_PLANE,
                                             viewpoint=viewpoint, scene_settle=settle)
            logs = list(run_suite(client, episodes, cfg, folder, extra={"evaluator": ck.stem}))
        typer.echo(f"  {ck.name}: {sum(lg['successes'] for lg in logs)} successes in {len(logs)} episodes")
        return logs

    typer.echo(f"selection: {len(cands)} candidates x {len(suite.episodes())} episodes ({objects}/{split}, seed {seed})")
    res = select_checkpoint(cands, suite, out, play, run=run, copy_to=(run / "selected.pt") if copy else None,
                            finalists=finalists, final_suite=final_suite, rank=rank,
                            label=lambda logs, folder: labelled_picks(logs, folder, label_trials, label_workers))
    for r in res["candidates"]:
        auroc = f"{100 * r['val_auroc']:.1f}" if r.get("val_auroc") is not None else "-"
        counts = ", ".join(f"{k} {v['successes']}/{v['attempts']}" for k, v in r["by_setting"].items())
        fin = (f"  final {100 * r['final_score']:5.1f} %, mean {100 * r['combined_score']:5.1f} %"
               if "final_score" in r else "")
        if "pick_score" in r:
            fin += f"  picks {100 * r.get('combined_pick_score', r['pick_score']):5.1f} %"
        if "pick_minus_selected" in r:
            fin += f" ({100 * r['pick_minus_selected']:+.1f} ± {100 * r['pick_minus_selected_se']:.1f} pp)"
        typer.echo(f"  {Path(r['checkpoint']).name:<22} cell {100 * r['score']:5.1f} % ({counts})  val AUROC {auroc}{fin}")
    typer.echo(f"selected {res['selected']} ({res['selected_by'].replace('_', ' ')} {100 * res['selected_score']:.1f} %); "
               f"{out / 'selection.json'}")
