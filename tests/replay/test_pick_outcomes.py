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
