"""``bench.pick_outcomes``: counts over labelled picks, rounds pooled; a folder without labels is named."""
from __future__ import annotations

import json

import pytest

from bench.pick_outcomes import main, pick_outcomes


def _folder(tmp_path, name, picks):
    d = tmp_path / name
    d.mkdir()
    eps = {}
    for i, (cell, coll, rob, q) in enumerate(picks):
        eps.setdefault(f"cluttered-{i // 2:04d}", []).append(
            {"cell": cell, "label_collision": coll, "label_robustness": rob, "q": q})
    (d / "pick-labels.json").write_text(json.dumps({"n_trials": 25, "episodes": eps}))
    return d


def test_counts_pool_the_rounds(tmp_path, capsys):
    a = _folder(tmp_path, "a", [("success", 0, 1.0, 0.9), ("collision", 25, 0.0, 0.8), ("slipped", 0, 0.4, 0.7)])
    b = _folder(tmp_path, "b", [("success", 2, 0.6, 0.5)])
    r = pick_outcomes([a, b])
    assert r["picks"] == 4 and r["cell"] == {"success": 2, "collision": 1, "slipped": 1}
    assert r["label_collision"] == 2 and r["label_below_half"] == 2
    assert r["mean_q"] == pytest.approx(0.725) and r["mean_label"] == pytest.approx(0.5)
    main([f"x={a}+{b}"])
    assert "| x | 4 | 2 | 1 | 1 | 0 | 2 | 2 | 0.725 / 0.500 |" in capsys.readouterr().out


def test_a_folder_without_labels_is_named(tmp_path):
    (tmp_path / "bare").mkdir()
    with pytest.raises(ValueError, match="bare has no pick-labels.json"):
        pick_outcomes([tmp_path / "bare"])
    with pytest.raises(SystemExit):
        main([f"x={tmp_path / 'bare'}"])


def test_the_collision_head_on_collided_and_other_picks(tmp_path, capsys):
    """With the episode logs beside the labels, the executed grasp's predicted collision is averaged
    over the picks the cell ended in a collision and over the others; a pick without a log is left out."""
    from clients.replay.episode import FORMAT, save_log

    d = tmp_path / "run"
    d.mkdir()
    picks = [("cluttered-0000", 0, "collision", 0.30), ("cluttered-0000", 1, "success", 0.02),
             ("cluttered-0001", 0, "collision", 0.10), ("cluttered-0001", 1, "slipped", 0.04)]
    eps = {}
    for ep, att, cell, _ in picks + [("cluttered-0002", 0, "success", None)]:  # the last has no log
        eps.setdefault(ep, []).append({"episode": ep, "attempt": att, "cell": cell, "label_collision": 0,
                                       "label_robustness": 1.0, "q": 0.8})
    (d / "pick-labels.json").write_text(json.dumps({"n_trials": 25, "episodes": eps}))
    for ep in ("cluttered-0000", "cluttered-0001"):
        atts = [{"index": att, "plan": {"response": {"grasps": [{"collision": c, "quality": 0.8}]}}}
                for e, att, _, c in picks if e == ep]
        save_log({"format": FORMAT, "episode": ep, "attempts": atts}, d / f"{ep}.msgpack")
    r = pick_outcomes([d])
    assert r["picks"] == 5
    assert r["predicted_collision_collided"] == pytest.approx(0.20)
    assert r["predicted_collision_other"] == pytest.approx(0.03)
    main([f"x={d}"])
    assert "| 0.200 / 0.030 |" in capsys.readouterr().out
