"""bench.front pairs a bench run's planning time with replay reports' GSR, and says which input is wrong."""
import json

import pytest

from bench.front import front_points, main


def _inputs(tmp_path):
    bench = {"machine": {"cpu": "cpu", "threads": 2}, "precision": "fp32",
             "rows": [{"part": "a", "config": "equigqnet", "x": 5, "total_p50": 9.7},
                      {"part": "a", "config": "equigqnet@k64", "x": 5, "total_p50": 1.6},
                      {"part": "a", "config": "equigqnet@k64", "x": 1, "total_p50": 0.3}]}
    (tmp_path / "bench.json").write_text(json.dumps(bench))
    cell = tmp_path / "cell"
    cell.mkdir()
    rows = [{"setting": s, "object_set": "household", "gsr": g, "gsr_se": 0.04, "weights_id": "0729e27787a5"}
            for s, g in (("isolated", 0.82), ("cluttered", 0.817))]
    (cell / "report.json").write_text(json.dumps({"rows": rows}))
    return bench, cell


def test_front_points_take_the_bench_p50_at_n_q_and_the_reports_gsr(tmp_path):
    bench, cell = _inputs(tmp_path)
    pts = front_points(bench, {"equigqnet@k64": cell})
    assert [(p["setting"], p["plan_s"], p["gsr"]) for p in pts] == [("isolated", 1.6, 0.82), ("cluttered", 1.6, 0.817)]
    pts = main(["--bench", str(tmp_path / "bench.json"), "--cell", f"equigqnet@k64={cell}", "--out",
                str(tmp_path / "f.png")])
    assert (tmp_path / "f.png").stat().st_size > 10_000 and json.loads((tmp_path / "f.json").read_text())["points"] == pts
    # a kept copy of the report (clients/replay/results/*.json) serves as well as its folder
    assert front_points(bench, {"equigqnet@k64": cell / "report.json"}) == pts


def test_a_point_is_on_the_front_unless_another_model_is_as_fast_and_as_good(tmp_path):
    bench, cell = _inputs(tmp_path)
    slower_worse = tmp_path / "slow"
    slower_worse.mkdir()
    rows = [{"setting": "isolated", "object_set": "household", "gsr": g, "gsr_se": 0.04, "weights_id": "3d53c10d4ba8"}
            for g in (0.80,)] + [{"setting": "cluttered", "object_set": "household", "gsr": 0.90, "gsr_se": 0.04,
                                  "weights_id": "3d53c10d4ba8"}]
    (slower_worse / "report.json").write_text(json.dumps({"rows": rows}))
    pts = front_points(bench, {"equigqnet@k64": cell, "equigqnet": slower_worse})
    on = {(p["label"], p["setting"]): p["on_front"] for p in pts}
    # isolated: 9.7 s at 80 % is beaten by 1.6 s at 82 %; cluttered: 90 % buys its 9.7 s
    assert on == {("equigqnet@k64", "isolated"): True, ("equigqnet@k64", "cluttered"): True,
                  ("equigqnet", "isolated"): False, ("equigqnet", "cluttered"): True}


def test_front_refuses_a_label_the_bench_did_not_run_and_a_folder_without_report(tmp_path):
    bench, cell = _inputs(tmp_path)
    with pytest.raises(ValueError, match="^cell: 'graspgen' is not a model of the bench run"):
        front_points(bench, {"graspgen": cell})
    with pytest.raises(ValueError, match="^cell: no report.json"):
        front_points(bench, {"equigqnet": tmp_path})
    with pytest.raises(SystemExit):
        main(["--bench", str(tmp_path / "bench.json"), "--cell", "no-equals-sign", "--out", str(tmp_path / "x.png")])
