"""What executed picks ended in, from labelled episode folders (``pick-labels.json``, written by
``equigq replay paired --picks`` or ``select --rank picks``): the cell's outcome counts next to
the label's, per LABEL=FOLDER[+FOLDER...] (rounds pooled). RESULTS Z reads collisions this way.
Where the folder also holds the episode logs, the evaluator's own collision prediction for the
executed grasp is averaged over the picks the cell ended in a collision and over the others: does
the collision head see the collisions the cell makes (RESULTS AB)?

    python -m bench.pick_outcomes light=A/rank+B/rank shipped=C/rank+D/rank
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

__all__ = ["pick_outcomes"]


def pick_outcomes(folders: list[str | Path]) -> dict:
    """Counts over every labelled pick of ``folders``: ``cell`` (the cell's outcomes), picks with a
    colliding label trial, picks labelled below 0.5, and the picks' mean q and label robustness."""
    from clients.replay.report import load_logs
    from clients.replay.select import PICK_LABELS

    rows, predicted = [], []
    for f in folders:
        path = Path(f) / PICK_LABELS
        if not path.is_file():
            raise ValueError(f"folders: {f} has no pick-labels.json (label it with `equigq replay paired --picks`)")
        picks = [r for ep in json.loads(path.read_text())["episodes"].values() for r in ep]
        rows += picks
        # keyed as the labeller keys its rows (clients.replay.label.label_attempts)
        executed = {(log["episode"], int(att["index"])): att["plan"]["response"]["grasps"][0]
                    for log in load_logs([f]) for att in log["attempts"] if att["plan"]["response"].get("grasps")}
        predicted += [(r["cell"] == "collision", executed[r["episode"], r["attempt"]]["collision"])
                      for r in picks if (r.get("episode"), r.get("attempt")) in executed]
    n = len(rows)

    def mean_collision(collided: bool) -> float:
        v = [c for hit, c in predicted if hit == collided]
        return sum(v) / len(v) if v else float("nan")
    return {"picks": n, "cell": dict(Counter(r["cell"] for r in rows)),
            "label_collision": sum(1 for r in rows if r.get("label_collision", 0) > 0),
            "label_below_half": sum(1 for r in rows if r["label_robustness"] < 0.5),
            "mean_q": sum(r["q"] for r in rows) / n if n else float("nan"),
            "mean_label": sum(r["label_robustness"] for r in rows) / n if n else float("nan"),
            "predicted_collision_collided": mean_collision(True),
            "predicted_collision_other": mean_collision(False)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="LABEL=FOLDER[+FOLDER...]")
    a = ap.parse_args(argv)
    print("| run | picks | success | collision | slipped | empty | picks with a colliding label trial | labelled < 0.5 | mean q / label "
          "| predicted collision: collided / other picks |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for item in a.runs:
        if "=" not in item:
            ap.error(f"runs: expected LABEL=FOLDER[+FOLDER...], got {item!r}")
        label, folders = item.split("=", 1)
        try:
            r = pick_outcomes(folders.split("+"))
        except ValueError as e:
            ap.error(str(e))
        c = r["cell"]
        print(f"| {label} | {r['picks']} | {c.get('success', 0)} | {c.get('collision', 0)} | {c.get('slipped', 0)} | "
              f"{c.get('empty', 0)} | {r['label_collision']} | {r['label_below_half']} | {r['mean_q']:.3f} / {r['mean_label']:.3f} | "
              f"{r['predicted_collision_collided']:.3f} / {r['predicted_collision_other']:.3f} |")


if __name__ == "__main__":
    main()
