"""The planning-latency benchmark runs end to end on a tiny budget and reports what it measured:
every servable model, ratios against EquiGQNet taken from the run's own p50s, the weights each
model ran, and the robot cell's per-attempt planning time from replay logs."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from bench.plan import DEFAULT_CONFIGS, bench_scene, main

#: a budget that runs every model in seconds; the slow ones still run fewer evaluations than the others
TINY = dict(n_q=(1, 2), n_g=(8,), iterations=1, samples=8, seeds_per_crop=8, slow_seeds=4, slow_iterations=0,
            slow_samples=2, slow_ng=4, threads=1, quiet=True)
SERVABLE = ("equigqnet", "early_fusion_c", "pointnetgpd_published", "pointnetgpd_light", "graspgen")


def tiny_equigqnet(path):
    """A checkpoint that holds model ``equigqnet`` (shrunk: 64 points, k = 4): what a retrained
    checkpoint passed with --weights equigqnet=PATH looks like to the bench."""
    import torch

    from model.config import ModelConfig
    from model.evaluator import GraspEvaluator
    from model.network import build_network

    cfg = ModelConfig(name="equigqnet", n_points=64, k=4, prop_widths=(4, 4, 4), maf_widths=(8, 8, 8, 8),
                      proj_dim=32, head_widths=(32, 16))
    torch.manual_seed(1)
    return GraspEvaluator(build_network(cfg), cfg, "tiny").save(path)


def cell_log(episode: int, times: list[tuple[float, float]], n_crops: int, evaluator: str = "equigqnet") -> dict:
    """A replay episode log as ``clients.replay.episode.run_episode`` writes it, reduced to what
    the planning-time report reads."""
    from clients.replay.episode import FORMAT

    atts = [{"index": k, "outcome": "success",
             "encode": {"response": {"crops": [{"index": i} for i in range(n_crops)],
                                     "timings": {"total_ms": 1e3 * e * 0.9}}},
             "plan": {"response": {"timings": {"total_ms": 1e3 * p * 0.9}}},
             "time": {"encode_s": e, "plan_s": p, "sim_s": 1.0}} for k, (e, p) in enumerate(times)]
    return {"format": FORMAT, "episode": f"cluttered-{episode}", "cluster": f"cluttered-{episode}", "kind": "cluttered",
            "evaluator": evaluator, "config": {"planner": {"method": "cem", "cem": None, "sampler": None,
                                                           "admissibility": None}},
            "server": {"name": evaluator, "weights_id": "abc", "random_init": False}, "attempts": atts}


@pytest.fixture(scope="module")
def cell_dir(tmp_path_factory):
    from clients.replay.episode import save_log

    d = tmp_path_factory.mktemp("cell")
    save_log(cell_log(0, [(0.1, 0.5), (0.2, 0.6)], n_crops=2), d / "a" / "cluttered-0.msgpack")
    save_log(cell_log(1, [(0.1, 0.9)], n_crops=3), d / "cluttered-1.msgpack")
    save_log(cell_log(2, [(0.05, 0.2)], n_crops=1, evaluator="pointnetgpd"), d / "cluttered-2.msgpack")
    return d


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, cell_dir):
    tmp = tmp_path_factory.mktemp("plan")
    ckpt = tiny_equigqnet(tmp / "eq.pt")
    out = tmp / "plan"
    res = main(weights={"equigqnet": ckpt}, cells={"cellA": cell_dir}, out=out, **TINY)
    return res, out, ckpt


def test_bench_scene_has_the_objects_it_says():
    pts, labels, cents = bench_scene(5, seed=1)
    assert pts.dtype == np.float32 and len(pts) == len(labels)
    assert sorted(set(labels.tolist())) == [-1, 0, 1, 2, 3, 4]
    for i in range(5):
        np.testing.assert_allclose(cents[i], pts[labels == i].mean(0), atol=1e-5)
        assert cents[i][2] > 0.02  # above the table


def test_default_configs_are_every_servable_model():
    assert DEFAULT_CONFIGS == SERVABLE


def test_plan_bench_smoke(tmp_path):
    out = tmp_path / "plan"
    res = main(configs=("equigqnet", "early_fusion_c"), n_q=(1, 2), n_g=(8,), iterations=1, samples=8,
               seeds_per_crop=8, slow_seeds=4, slow_iterations=0, slow_samples=2, slow_ng=4, threads=1, out=out,
               quiet=True)
    assert out.with_suffix(".png").stat().st_size > 10_000
    assert json.loads(out.with_suffix(".json").read_text())["reference"] == "equigqnet"
    rows = {(r["part"], r["config"], r["x"]): r for r in res["rows"]}
    assert len(rows) == 6
    a_fast, a_slow = rows[("a", "equigqnet", 2)], rows[("a", "early_fusion_c", 2)]
    assert a_fast["mode"] == "measured" and a_slow["mode"] == "extrap."
    # The slow path stands for as many evaluations as the reference ran, though it ran fewer.
    assert a_slow["evaluations"] == a_fast["evaluations"] and a_slow["measured_evaluations"] == 2 * 4
    assert a_fast["total_p50"] >= a_fast["encode_s"] + a_fast["score_s"]
    assert "EXTRAPOLATED" in res["markdown"] and "threads" in res["markdown"]
    assert res["speedup_at_nq"]["n_q"] == 2 and res["speedup_at_nq"]["early_fusion_c"] > 0


def test_every_model_appears_at_every_point(full_run):
    res, out, _ = full_run
    got = {(r["part"], r["config"], r["x"]) for r in res["rows"]}
    want = {("a", c, q) for c in SERVABLE for q in (1, 2)} | {("b", c, 8) for c in SERVABLE}
    assert got == want
    assert set(res["models"]) == set(SERVABLE)
    modes = {r["config"]: r["mode"] for r in res["rows"]}
    assert {c for c, m in modes.items() if m == "extrap."} == {"early_fusion_c", "pointnetgpd_published"}
    assert res["precision"] == "fp32" and res["machine"]["threads"] == 1
    assert {m["precision"] for m in res["models"].values()} == {"fp32"}
    for c in SERVABLE:
        assert f"| a | {c} | N_q=2 |" in res["markdown"]
    assert json.loads(out.with_suffix(".json").read_text())["models"] == res["models"]


def test_ratios_are_the_runs_own_p50s(full_run):
    res, _, _ = full_run
    p50 = {(r["part"], r["config"], r["x"]): r["total_p50"] for r in res["rows"]}
    assert res["reference"] == "equigqnet" and "equigqnet" not in res["speedup"]
    for c in SERVABLE[1:]:
        for q in (1, 2):
            assert res["speedup"][c]["a"][str(q)] == pytest.approx(p50[("a", c, q)] / p50[("a", "equigqnet", q)],
                                                                    rel=1e-12)
            assert p50[("a", c, q)] > 0
        assert res["speedup"][c]["b"]["8"] == pytest.approx(p50[("b", c, 8)] / p50[("b", "equigqnet", 8)], rel=1e-12)
        assert res["speedup_at_nq"][c] == res["speedup"][c]["a"]["2"]
        # the ratio table prints the same numbers
        assert f"| {c} | " in res["markdown"] and f"{res['speedup'][c]['a']['2']:.2f}x" in res["markdown"]


def test_weights_option_benches_that_checkpoint(full_run):
    res, _, ckpt = full_run
    eq = res["models"]["equigqnet"]
    assert eq["weights_id"] == hashlib.sha256(ckpt.read_bytes()).hexdigest()[:12]
    assert eq["source"] == str(ckpt) and eq["n_points"] == 64 and not eq["random_init"]
    # the others: shipped weights where model/weights/<name>.pt exists, else a seeded random init, said so
    from model.evaluator import WEIGHTS_DIR

    for c in SERVABLE[1:]:
        m = res["models"][c]
        shipped = (WEIGHTS_DIR / f"{c}.pt").exists()
        assert m["random_init"] == (not shipped)
        assert ("shipped" in m["source"]) == shipped and ("RANDOM INIT" in m["source"]) == (not shipped)
        assert f"{c} {m['weights_id']} ({m['source']})" in res["markdown"]


def test_cell_planning_time_next_to_the_bench(full_run):
    res, _, _ = full_run
    rows = {r["evaluator"]: r for r in res["cells"]["cellA"]}
    assert set(rows) == {"equigqnet", "pointnetgpd_light"}  # the old name "pointnetgpd" resolved
    eq = rows["equigqnet"]
    per_attempt = [0.1 + 0.5, 0.2 + 0.6, 0.1 + 0.9]
    assert eq["attempts"] == 3 and eq["episodes"] == 2
    assert eq["plan_s_p50"] == pytest.approx(np.median(per_attempt))
    assert eq["plan_s_mean"] == pytest.approx(np.mean(per_attempt))
    assert eq["server_s_p50"] == pytest.approx(0.9 * np.median(per_attempt))
    assert eq["crops_p50"] == 2 and eq["bench_n_q"] == 2
    bench = next(r["total_p50"] for r in res["rows"] if r["part"] == "a" and r["config"] == "equigqnet" and r["x"] == 2)
    assert eq["bench_p50_s"] == bench and eq["cell_over_bench"] == pytest.approx(eq["plan_s_p50"] / bench)
    assert rows["pointnetgpd_light"]["bench_n_q"] == 1
    assert "| cellA | equigqnet | 3 | 2 |" in res["markdown"]


def test_bf16_is_passed_to_every_model(tmp_path):
    res = main(configs=("equigqnet", "graspgen"), precision="bf16", out=tmp_path / "p",
               **{**TINY, "n_q": (1,), "n_g": (4,)})
    assert res["precision"] == "bf16" and res["machine"]["dtype"] == "bfloat16"
    assert "dtype bfloat16 (every model)" in res["markdown"]
    assert {m["precision"] for m in res["models"].values()} == {"bf16"}


def test_plan_bench_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="config"):
        main(configs=("nope",), out=tmp_path / "x", quiet=True)
    with pytest.raises(ValueError, match="n_q"):
        main(n_q=(0,), out=tmp_path / "x", quiet=True)
    with pytest.raises(ValueError, match="^precision: .*'fp16'"):
        main(precision="fp16", out=tmp_path / "x", quiet=True)
    with pytest.raises(ValueError, match="^weights: unknown model 'nope'"):
        main(weights={"nope": tmp_path / "w.pt"}, out=tmp_path / "x", quiet=True)
    with pytest.raises(ValueError, match="^weights: model 'graspgen' is not among"):
        main(configs=("equigqnet",), weights={"graspgen": tmp_path / "w.pt"}, out=tmp_path / "x", quiet=True)
    with pytest.raises(ValueError, match="^weights: no checkpoint file"):
        main(weights={"equigqnet": tmp_path / "missing.pt"}, out=tmp_path / "x", quiet=True)
    ckpt = tiny_equigqnet(tmp_path / "eq.pt")
    with pytest.raises(ValueError, match="^weights: .* holds model 'equigqnet', not 'graspgen'"):
        main(weights={"graspgen": ckpt}, out=tmp_path / "x", quiet=True)
    with pytest.raises(ValueError, match="^cells: .* is not a folder"):
        main(cells={"x": tmp_path / "nowhere"}, out=tmp_path / "x", quiet=True)
    with pytest.raises(ValueError, match="^cells: no replay episode logs"):
        main(cells={"x": tmp_path}, out=tmp_path / "x", quiet=True)
    assert not (tmp_path / "x.json").exists()  # all refused before any timing


@pytest.mark.parametrize("args, option, says", [
    (["--precision", "fp16"], "--precision", "fp16"),
    (["--weights", "nope=/tmp/w.pt"], "--weights", "unknown model 'nope'"),
    (["--weights", "equigqnet"], "--weights", "NAME=PATH"),
    (["--cell", "only-a-label"], "--cell", "LABEL=REPLAY_DIR"),
    (["--configs", "equigqnet,nope"], "--configs", "unknown model 'nope'"),
    (["--slow-budget", "1,2"], "--slow-budget", "seeds,iterations,samples,max_ng"),
])
def test_cli_errors_name_the_option(tmp_path, args, option, says):
    from cli import app

    r = CliRunner().invoke(app, ["bench", "plan", "--out", str(tmp_path / "x"), *args])
    assert r.exit_code == 2, r.output
    text = " ".join(r.output.split())  # rich wraps the error box
    assert option in text and says in text
    assert not (tmp_path / "x.json").exists()


def test_cli_runs_with_weights_and_cell(tmp_path, cell_dir):
    from cli import app

    ckpt = tiny_equigqnet(tmp_path / "eq.pt")
    r = CliRunner().invoke(app, ["bench", "plan", "--configs", "equigqnet,pointnetgpd_light", "--n-q", "1",
                                 "--n-g", "4", "--iterations", "0", "--samples", "4", "--seeds-per-crop", "4",
                                 "--threads", "1", "--weights", f"equigqnet={ckpt}", "--cell", f"c1={cell_dir}",
                                 "--out", str(tmp_path / "p")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "p.json").read_text())
    assert res["models"]["equigqnet"]["source"] == str(ckpt)
    assert {c["evaluator"] for c in res["cells"]["c1"]} == {"equigqnet", "pointnetgpd_light"}
    assert set(res["speedup"]) == {"pointnetgpd_light"}


def test_a_variant_label_benches_a_second_checkpoint_of_one_model(tmp_path):
    """equigqnet@k16 runs its own checkpoint next to equigqnet's, ratios against the chosen reference."""
    import dataclasses

    import torch

    from model.evaluator import GraspEvaluator
    from model.network import build_network

    full = tiny_equigqnet(tmp_path / "eq.pt")
    ev = GraspEvaluator.from_checkpoint(full)
    cfg = dataclasses.replace(ev.config, pool_k=16)
    torch.manual_seed(1)
    local = GraspEvaluator(build_network(cfg), cfg, "tiny-k16").save(tmp_path / "k16.pt")
    from clients.replay.episode import save_log

    log = cell_log(0, [(0.1, 0.5)], n_crops=1)  # a cell that served the k16 weights under the name equigqnet
    log["server"]["weights_id"] = hashlib.sha256(local.read_bytes()).hexdigest()[:12]
    save_log(log, tmp_path / "cell" / "cluttered-0.msgpack")
    res = main(configs=("equigqnet", "equigqnet@k16", "graspgen"), reference="equigqnet@k16",
               weights={"equigqnet": full, "equigqnet@k16": local}, cells={"k16cell": tmp_path / "cell"},
               out=tmp_path / "p", **{**TINY, "n_q": (1,), "n_g": (4,)})
    (cell,) = res["cells"]["k16cell"]
    assert cell["bench_model"] == "equigqnet@k16" and cell["evaluator"] == "equigqnet"
    assert res["reference"] == "equigqnet@k16"
    assert res["models"]["equigqnet@k16"]["pool_k"] == 16 and res["models"]["equigqnet"]["pool_k"] == 0
    assert res["models"]["equigqnet@k16"]["weights_id"] == hashlib.sha256(local.read_bytes()).hexdigest()[:12]
    p50 = {r["config"]: r["total_p50"] for r in res["rows"] if r["part"] == "a" and r["x"] == 1}
    assert set(p50) == {"equigqnet", "equigqnet@k16", "graspgen"}
    assert res["speedup"]["equigqnet"]["a"]["1"] == pytest.approx(p50["equigqnet"] / p50["equigqnet@k16"])
    with pytest.raises(ValueError, match="^weights: the variant labels"):
        main(configs=("equigqnet@k16",), out=tmp_path / "x", quiet=True)
    with pytest.raises(ValueError, match="^reference: 'graspgen' is not among"):
        main(configs=("equigqnet",), reference="graspgen", out=tmp_path / "x", quiet=True)
    with pytest.raises(ValueError, match="^configs: empty variant"):
        main(configs=("equigqnet@",), out=tmp_path / "x", quiet=True)
