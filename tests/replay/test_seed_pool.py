"""``bench.seed_pool``: suites of two seeds pooled as the mean of their figures, with the SE of
that mean from their independent SEs; a group missing from one suite is left out."""
from __future__ import annotations

import json
import math

import pytest

from bench.seed_pool import main, pool_gap, pool_paired, pool_reports


def _write(path, obj):
    path.write_text(json.dumps(obj))
    return str(path)


def test_pooled_reports_and_paired_differences(tmp_path):
    row = lambda gsr, se, **kw: {"evaluator": "equigqnet", "object_set": "household", "setting": "cluttered",
                                 "attempts": 100, "gsr": gsr, "gsr_se": se, **kw}
    a = _write(tmp_path / "a.json", {"rows": [row(0.9, 0.03, dr=0.8, dr_se=0.04),
                                              {**row(0.5, 0.1), "setting": "isolated"}]})
    b = _write(tmp_path / "b.json", {"rows": [row(0.8, 0.04, dr=0.9, dr_se=0.03)]})
    (r,) = pool_reports([a, b])  # isolated is in one suite only
    assert r["gsr"] == pytest.approx(0.85) and r["gsr_se"] == pytest.approx(0.025)  # sqrt(.03² + .04²) / 2
    assert r["dr"] == pytest.approx(0.85) and r["dr_se"] == pytest.approx(0.025) and r["attempts"] == 200

    p = lambda d, se: {"light": [{"setting": "cluttered", "gsr_diff": d, "gsr_diff_se": se,
                                  "dr_diff": d, "dr_diff_se": se}]}
    x, y = _write(tmp_path / "x.json", p(-0.035, 0.029)), _write(tmp_path / "y.json", p(-0.019, 0.023))
    (q,) = pool_paired([x, y])
    assert q["gsr_diff"] == pytest.approx(-0.027)
    assert q["gsr_diff_se"] == pytest.approx(math.hypot(0.029, 0.023) / 2)
    assert q["gsr_within_1se"] is False and q["dr_within_1se"] is False  # -2.7 pp with an SE of 1.9
    (q,) = pool_paired([_write(tmp_path / "z.json", p(-0.01, 0.02)), y])
    assert q["gsr_within_1se"] is True
    assert "| light | cluttered | 2 | -2.7 ± 1.9 | -2.7 ± 1.9 | no / no |" in main(["paired", x, y])
    with pytest.raises(SystemExit):
        main(["pooled", x])


def test_gap_between_two_pools_is_unpaired(tmp_path):
    row = lambda objs, gsr, se, **kw: {"evaluator": "equigqnet", "object_set": objs, "setting": "cluttered",
                                       "attempts": 100, "gsr": gsr, "gsr_se": se, **kw}
    t0 = _write(tmp_path / "t0.json", {"rows": [row("pybullet", 0.94, 0.03, dr=0.93, dr_se=0.026)]})
    t1 = _write(tmp_path / "t1.json", {"rows": [row("pybullet", 0.89, 0.04, dr=0.83, dr_se=0.05)]})
    h0 = _write(tmp_path / "h0.json", {"rows": [row("household", 0.86, 0.035, dr=0.95, dr_se=0.03),
                                                {**row("household", 0.9, 0.03), "setting": "isolated"}]})
    (g,) = pool_gap([t0, t1], [h0])  # isolated is in one pool only
    assert g["gsr_diff"] == pytest.approx(0.86 - 0.915)
    assert g["gsr_diff_se"] == pytest.approx(math.hypot(0.035, math.hypot(0.03, 0.04) / 2))
    assert g["dr_diff"] == pytest.approx(0.95 - 0.88) and g["suites"] == (2, 1)
    assert "| equigqnet | cluttered | household - pybullet | 2 + 1 | -5.5 ± 4.3 | +7.0 ± 4.1 |" in \
        main(["gap", t0, t1, "--", h0])
    with pytest.raises(SystemExit):
        main(["gap", t0, h0])
    with pytest.raises(ValueError, match="files_a"):
        pool_gap([], [h0])


def test_cli_help_and_missing_files_are_usage_messages_not_tracebacks(tmp_path):
    t0 = _write(tmp_path / "t0.json", {"rows": []})
    with pytest.raises(SystemExit) as e:
        main(["paired", "--help"])
    assert "Pool replay results over suite seeds" in str(e.value.code)
    with pytest.raises(SystemExit) as e:
        main(["report", t0, str(tmp_path / "nope.json")])
    assert e.value.code == f"report: not a file: {tmp_path / 'nope.json'}"
    with pytest.raises(SystemExit) as e:  # the separator is not a file
        main(["gap", t0, "--", str(tmp_path / "h.json")])
    assert "not a file" in str(e.value.code) and "--" not in str(e.value.code).split(": ", 2)[-1]
