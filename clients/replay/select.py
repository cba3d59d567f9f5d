"""Checkpoint selection by the cell: every candidate checkpoint of a training run plays the same
small, seeded replay suite on **validation** objects, and the one with the highest grasp success
rate is chosen. Validation AUROC (from the run's ``metrics.jsonl``) is reported next to it as a
diagnostic only: on the shipped weights it did not track the cell (issue 13).

The score of a candidate is the mean over the suite's settings (isolated, cluttered) of successes
per *episode-attempt*, where an episode in which the planner found no admissible grasp counts as
one failed attempt: a checkpoint cannot win by refusing to plan. Ties go to the later checkpoint
(more training, same cell result).

``rank="picks"`` ranks the finalists by their **pick score** instead: the same episodes, each
executed pick replaced by its label robustness (``clients.replay.label.label_picks``: 25 trials of
the dataset's full protocol in the scene as the attempt saw it), an episode without an attempt
again one failure. A pick's success in the cell is one Bernoulli draw of its robustness; the label
is the mean of 25, so candidates a few pp apart, which the cell's paired SE (2.6-8.5 pp on the
default suite) cannot separate, can be (clients/replay/RESULTS.md X, Result 2b). It costs about
15 min of a core per candidate and round on the default suite, on top of the ~4 min of playing it.

The winner's suite score is optimistic (it is the maximum of several noisy scores on the same
episodes); the numbers to report come from the separate test suites, never from this one.
"""
from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from clients.replay.suite import EpisodeSpec

__all__ = ["SelectionSuite", "candidate_checkpoints", "cell_score", "labelled_picks", "pick_difference", "pick_score",
           "select_checkpoint"]

RANKS = ("cell", "picks")
PICK_LABELS = "pick-labels.json"

log = logging.getLogger("equigq.replay")


@dataclass(frozen=True)
class SelectionSuite:
    """The seeded validation suite every candidate plays. Defaults: 20 objects x 2 poses isolated
    + 8 cluttered scenes of 5 objects from the mixed set's val split (about 4 min per candidate
    on one core). Smaller suites cannot tell checkpoints apart: with 10 x 2 + 4, three early
    EquiGQNet v2 checkpoints scored 12, 14 and 13 of 20 isolated (MODEL_CARD.md)."""

    n_objects: int = 20
    poses: int = 2
    scenes: int = 8
    objects_per_scene: int = 5
    object_set: str = "mixed"
    split: str = "val"
    seed: int = 0
    settle: str = "rest"  # clients.replay.episode.SCENE_SETTLES; selections before 2026-12-24 (RESULTS V) played "v1"

    def __post_init__(self) -> None:
        from clients.replay.episode import SCENE_SETTLES

        if self.settle not in SCENE_SETTLES:
            raise ValueError(f"settle: expected one of {SCENE_SETTLES}, got {self.settle!r}")
        if self.split == "test":
            raise ValueError("split: selection must never see test objects; use val (or train)")
        if self.n_objects < 0 or self.poses < 1 or self.scenes < 0 or (self.n_objects == 0 and self.scenes == 0):
            raise ValueError("n_objects / scenes: the suite needs at least one episode")

    def episodes(self) -> list[EpisodeSpec]:
        from clients.replay.suite import cluttered_episodes, isolated_episodes

        eps: list[EpisodeSpec] = []
        if self.n_objects:
            eps += isolated_episodes(self.n_objects, self.poses, self.seed, self.object_set, self.split, self.settle)
        if self.scenes:
            eps += cluttered_episodes(self.scenes, self.objects_per_scene, self.seed, self.object_set, self.split,
                                      self.settle)
        return eps


def candidate_checkpoints(run: Path) -> list[Path]:
    """``run/candidates/step-*.pt`` in step order (the trainer writes one per validation), else
    ``run/final.pt``."""
    run = Path(run)
    cands = sorted((run / "candidates").glob("step-*.pt"), key=lambda p: int(p.stem.split("-")[1]))
    if not cands and (run / "final.pt").exists():
        cands = [run / "final.pt"]
    if not cands:
        raise ValueError(f"run: {run} has no candidates/step-*.pt and no final.pt")
    return cands


def cell_score(logs: list[dict]) -> dict:
    """``score`` = mean over settings of successes / max(attempts, 1) per episode summed (an
    episode without an attempt counts as one failure), with the per-setting counts."""
    per: dict[str, list[int]] = {}
    for lg in logs:
        s, a = per.setdefault(lg["kind"], [0, 0]), max(int(lg["n_attempts"]), 1)
        s[0] += int(lg["successes"])
        s[1] += a
    if not per:
        raise ValueError("logs: empty")
    rates = {k: v[0] / v[1] for k, v in per.items()}
    return {"score": sum(rates.values()) / len(rates), "by_setting": {k: {"successes": v[0], "attempts": v[1],
                                                                        "gsr": rates[k]} for k, v in per.items()}}


def _pick_clusters(logs: list[dict], rows: list[dict]) -> dict[str, dict[str, list[float]]]:
    """setting -> bootstrap cluster (isolated: the object; cluttered: the scene) -> [summed label
    robustness of its picks, its episode-attempts as ``cell_score`` counts them]."""
    lab: dict[str, float] = defaultdict(float)
    for r in rows:
        lab[r["episode"]] += float(r["label_robustness"])
    per: dict[str, dict[str, list[float]]] = {}
    for lg in logs:
        cl = lg["spec"]["objects"][0]["object_id"] if lg["kind"] == "isolated" else lg["episode"]
        c = per.setdefault(lg["kind"], {}).setdefault(cl, [0.0, 0.0])
        c[0] += lab.get(lg["episode"], 0.0)
        c[1] += max(int(lg["n_attempts"]), 1)
    return per


def pick_score(logs: list[dict], rows: list[dict]) -> dict:
    """``cell_score`` with each executed attempt's success (0 or 1) replaced by its label
    robustness (``rows``: ``label_picks`` of ``logs``): ``score`` = mean over settings of
    sum_attempts rho / max(attempts, 1) per episode summed, so a refusal still counts as a failure."""
    if not logs:
        raise ValueError("logs: empty")
    known = {lg["episode"] for lg in logs}
    if stray := sorted({r["episode"] for r in rows} - known):
        raise ValueError(f"rows: labels of episodes not in logs: {stray[:3]}")
    per = {k: [sum(v[0] for v in c.values()), sum(v[1] for v in c.values())] for k, c in _pick_clusters(logs, rows).items()}
    rates = {k: v[0] / v[1] for k, v in per.items()}
    return {"score": sum(rates.values()) / len(rates),
            "by_setting": {k: {"label_robustness": v[0], "attempts": v[1], "rate": rates[k]} for k, v in per.items()}}


def pick_difference(a: tuple[list[dict], list[dict]], b: tuple[list[dict], list[dict]]) -> tuple[float, float]:
    """``pick_score`` of a minus that of b, each ``(logs, rows)`` of the same suite, and its SE: per
    setting the paired cluster bootstrap over the shared clusters (``clients.replay.stats``); the
    settings' clusters are disjoint, so the mean over settings has SE sqrt(sum SE^2) / n_settings."""
    from clients.replay.stats import paired_difference

    ca, cb = _pick_clusters(*a), _pick_clusters(*b)
    if set(ca) != set(cb) or any(set(ca[k]) != set(cb[k]) for k in ca):
        raise ValueError("a, b: not the same suite (their settings or clusters differ)")
    diffs, ses = [], []
    for k in sorted(ca):
        keys = sorted(ca[k])
        na, da = (list(x) for x in zip(*(ca[k][c] for c in keys)))
        nb, db = (list(x) for x in zip(*(cb[k][c] for c in keys)))
        d, se = paired_difference(na, da, nb, db)
        diffs.append(d)
        ses.append(se)
    return sum(diffs) / len(diffs), math.sqrt(sum(se * se for se in ses)) / len(ses)


def pick_difference_rounds(a: list[tuple[list[dict], list[dict]]],
                           b: list[tuple[list[dict], list[dict]]]) -> tuple[float, float]:
    """``pick_difference`` over several rounds (independent suites, the same ones for a and b, in
    the same order): the mean of the rounds' differences and its SE sqrt(sum SE_r^2) / n_rounds."""
    if not a or len(a) != len(b):
        raise ValueError(f"a, b: expected the same number (>= 1) of rounds, got {len(a)} and {len(b)}")
    d = [pick_difference(x, y) for x, y in zip(a, b)]
    return sum(x for x, _ in d) / len(d), math.sqrt(sum(e * e for _, e in d)) / len(d)


def _label_one(log: dict, n_trials: int) -> list[dict]:
    from clients.replay.label import label_picks

    return label_picks([log], {"all"}, n_trials, progress=False)  # labelled_picks logs the whole run's progress


def labelled_picks(logs: list[dict], folder: Path, n_trials: int = 25, workers: int = 1) -> list[dict]:
    """``label_picks`` of every log's executed attempts, cached per episode in
    ``folder/pick-labels.json`` (written after each episode, so an interrupted labelling resumes;
    a cache made with another ``n_trials`` is refused). ``workers`` > 1: episodes in parallel
    processes (each rebuilds its own PyBullet world)."""
    if isinstance(n_trials, bool) or not isinstance(n_trials, int) or n_trials < 1:
        raise ValueError(f"n_trials: expected an integer >= 1, got {n_trials!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    folder = Path(folder)
    f = folder / PICK_LABELS
    cache = json.loads(f.read_text()) if f.exists() else {"n_trials": n_trials, "episodes": {}}
    if cache["n_trials"] != n_trials:
        raise ValueError(f"n_trials: {f} was labelled with {cache['n_trials']} trials, not {n_trials}")
    todo = [lg for lg in logs if lg["episode"] not in cache["episodes"]]
    if todo:
        folder.mkdir(parents=True, exist_ok=True)
        t0, n_att = time.monotonic(), sum(int(lg["n_attempts"]) for lg in todo)

        def store(lg, rows, k, done_att):
            cache["episodes"][lg["episode"]] = rows
            tmp = f.with_suffix(".tmp")
            tmp.write_text(json.dumps(cache) + "\n")
            tmp.replace(f)
            el = time.monotonic() - t0
            rate = done_att / el if el > 0 else float("nan")
            log.info("labelled picks of %s: %d/%d episodes, %d/%d attempts, %.2f attempts/s, ETA %.0f s",
                     folder.name, k, len(todo), done_att, n_att, rate, (n_att - done_att) / rate if rate > 0 else float("nan"))

        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        from contextlib import nullcontext

        # spawn: the parent holds a PyBullet client of its own (the suite it just played)
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) if workers > 1 else nullcontext() as ex:
            labels = (ex.map if ex else map)(_label_one, todo, [n_trials] * len(todo))
            done = 0
            for k, (lg, rows) in enumerate(zip(todo, labels), 1):
                done += int(lg["n_attempts"])
                store(lg, rows, k, done)
    return [r for lg in logs for r in cache["episodes"][lg["episode"]]]


def _val_metrics(run: Path) -> dict[int, dict]:
    f = Path(run) / "metrics.jsonl"
    if not f.exists():
        return {}
    rows = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
    return {int(r["step"]): r for r in rows}


def select_checkpoint(candidates: list[Path], suite: SelectionSuite, out: Path,
                      play: Callable[[Path, list[EpisodeSpec], Path], list[dict]],
                      run: Path | None = None, copy_to: Path | None = None, finalists: int = 0,
                      final_suite: SelectionSuite | None = None, rank: str = "cell",
                      label: Callable[[list[dict], Path], list[dict]] | None = None) -> dict:
    """Play ``suite`` with every candidate (``play(checkpoint, episodes, folder) -> logs``; logs
    already in ``folder`` are reused, so an interrupted selection resumes), pick the best and
    write ``out/selection.json``; ``copy_to`` receives a copy of the winner.

    finalists > 0: the best ``finalists`` of that round also play ``final_suite`` (other seeded
    episodes, in ``out/final-seed<seed>/``), and the best mean of their two scores wins. The
    maximum of many noisy scores favours the luckiest candidate: one round's SE is ~6 pp, and
    checkpoints of one run differ by about that much (MODEL_CARD.md "First cell reads").

    rank "picks": the finalists (every candidate when finalists is 0) are labelled
    (``label(logs, folder) -> rows``, e.g. ``labelled_picks``) on each round they played and the
    best mean ``pick_score`` over those rounds wins; each other one gets its paired difference to
    the winner (``pick_minus_selected`` and its SE)."""
    if rank not in RANKS:
        raise ValueError(f"rank: expected one of {RANKS}, got {rank!r}")
    if rank == "picks" and label is None:
        raise ValueError("label: needed when rank is 'picks'")
    if isinstance(finalists, bool) or not isinstance(finalists, int) or finalists < 0:
        raise ValueError(f"finalists: expected an integer >= 0, got {finalists!r}")
    if finalists and final_suite is None:
        raise ValueError("final_suite: needed when finalists > 0")
    if finalists and final_suite.seed == suite.seed:
        raise ValueError(f"final_suite: its seed must differ from the first round's ({suite.seed}), or it replays "
                         "the same episodes")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    episodes = suite.episodes()
    val = _val_metrics(run) if run is not None else {}
    rows, played = [], defaultdict(list)  # candidate index -> [(logs, folder)] per round
    for ck in candidates:
        logs = play(Path(ck), episodes, out / Path(ck).stem)
        played[len(rows)].append((logs, out / Path(ck).stem))
        r = {"checkpoint": str(ck), **cell_score(logs), "episodes": len(logs)}
        step = int(Path(ck).stem.split("-")[1]) if Path(ck).stem.startswith("step-") else None
        if step is not None and step in val:
            r.update(step=step, seen_grasps=val[step].get("seen_grasps"), val_auroc=val[step].get("auroc"),
                     val_loss=val[step].get("val_loss"))
        rows.append(r)
        log.info("selection: %s scores %.3f (%s)", ck, r["score"], r["by_setting"])
    # ties go to the later checkpoint (more training at the same cell score)
    ranked = sorted(range(len(rows)), key=lambda i: (rows[i]["score"], i), reverse=True)
    best, key = ranked[0], "score"
    result: dict = {"suite": suite.__dict__, "candidates": rows}
    if finalists:
        final_eps = final_suite.episodes()
        folder = out / f"final-seed{final_suite.seed}"
        for i in ranked[:finalists]:
            logs = play(Path(rows[i]["checkpoint"]), final_eps, folder / Path(rows[i]["checkpoint"]).stem)
            played[i].append((logs, folder / Path(rows[i]["checkpoint"]).stem))
            fin = cell_score(logs)
            rows[i].update(final_score=fin["score"], final_by_setting=fin["by_setting"],
                           combined_score=(rows[i]["score"] + fin["score"]) / 2)
        best = max(ranked[:finalists], key=lambda i: (rows[i]["combined_score"], i))
        key = "combined_score"
        result["final_suite"] = final_suite.__dict__
    if rank == "picks":
        pool = ranked[:finalists] if finalists else ranked
        labelled = {i: [(logs, label(logs, folder)) for logs, folder in played[i]] for i in pool}
        for i in pool:
            sc = [pick_score(*lr)["score"] for lr in labelled[i]]
            rows[i]["pick_score"] = sc[0]
            if finalists:
                rows[i].update(final_pick_score=sc[1], combined_pick_score=sum(sc) / len(sc))
        key = "combined_pick_score" if finalists else "pick_score"
        best = max(pool, key=lambda i: (rows[i][key], i))
        for i in pool:
            if i != best:
                d, se = pick_difference_rounds(labelled[i], labelled[best])
                rows[i].update(pick_minus_selected=d, pick_minus_selected_se=se)
    result.update(rank=rank)
    result.update(selected=rows[best]["checkpoint"], selected_score=rows[best][key], selected_by=key)
    if copy_to is not None:
        shutil.copyfile(rows[best]["checkpoint"], copy_to)
        result["copied_to"] = str(copy_to)
    (out / "selection.json").write_text(json.dumps(result, indent=1) + "\n")
    return result
