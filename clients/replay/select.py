"""Checkpoint selection by the cell: every candidate checkpoint of a training run plays the same
small, seeded replay suite on **validation** objects, and the one with the highest grasp success
rate is chosen. Validation AUROC (from the run's ``metrics.jsonl``) is reported next to it as a
diagnostic only: on the shipped weights it did not track the cell (issue 13).

The score of a candidate is the mean over the suite's settings (isolated, cluttered) of successes
per *episode-attempt*, where an episode in which the planner found no admissible grasp counts as
one failed attempt: a checkpoint cannot win by refusing to plan. Ties go to the later checkpoint
(more training, same cell result).

The winner's suite score is optimistic (it is the maximum of several noisy scores on the same
episodes); the numbers to report come from the separate test suites, never from this one.
"""
from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from clients.replay.suite import EpisodeSpec

__all__ = ["SelectionSuite", "candidate_checkpoints", "cell_score", "select_checkpoint"]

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


def _val_metrics(run: Path) -> dict[int, dict]:
    f = Path(run) / "metrics.jsonl"
    if not f.exists():
        return {}
    rows = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
    return {int(r["step"]): r for r in rows}


def select_checkpoint(candidates: list[Path], suite: SelectionSuite, out: Path,
                      play: Callable[[Path, list[EpisodeSpec], Path], list[dict]],
                      run: Path | None = None, copy_to: Path | None = None, finalists: int = 0,
                      final_suite: SelectionSuite | None = None) -> dict:
    """Play ``suite`` with every candidate (``play(checkpoint, episodes, folder) -> logs``; logs
    already in ``folder`` are reused, so an interrupted selection resumes), pick the best and
    write ``out/selection.json``; ``copy_to`` receives a copy of the winner.

    finalists > 0: the best ``finalists`` of that round also play ``final_suite`` (other seeded
    episodes, in ``out/final-seed<seed>/``), and the best mean of their two scores wins. The
    maximum of many noisy scores favours the luckiest candidate: one round's SE is ~6 pp, and
    checkpoints of one run differ by about that much (MODEL_CARD.md "First cell reads")."""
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
    rows = []
    for ck in candidates:
        logs = play(Path(ck), episodes, out / Path(ck).stem)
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
            fin = cell_score(logs)
            rows[i].update(final_score=fin["score"], final_by_setting=fin["by_setting"],
                           combined_score=(rows[i]["score"] + fin["score"]) / 2)
        best = max(ranked[:finalists], key=lambda i: (rows[i]["combined_score"], i))
        key = "combined_score"
        result["final_suite"] = final_suite.__dict__
    result.update(selected=rows[best]["checkpoint"], selected_score=rows[best][key], selected_by=key)
    if copy_to is not None:
        shutil.copyfile(rows[best]["checkpoint"], copy_to)
        result["copied_to"] = str(copy_to)
    (out / "selection.json").write_text(json.dumps(result, indent=1) + "\n")
    return result
