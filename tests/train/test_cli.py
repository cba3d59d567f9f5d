"""`equigq train` then `equigq eval` (table and map) end to end on the toy folder."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli import app


def test_train_then_eval_table_and_map(toy_data, cache_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("EQUIGQ_CACHE", str(cache_dir))
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", "--config", "graspgen", "--data", str(toy_data), "--val", str(toy_data),
                                 "--out", str(run), "--epochs", "1", "--n-points", "64", "--threads", "1",
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    assert (run / "final.pt").exists() and (run / "last.pt").exists()
    assert "(auto: " in r.output  # the default precision says how it chose
    ck = torch.load(run / "final.pt", weights_only=True)
    assert ck["config"]["n_points"] == 64 and ck["meta"]["epochs_done"] == 1.0
    r = CliRunner().invoke(app, ["eval", "--weights", str(run / "final.pt"), "--data", str(toy_data),
                                 "--json", str(tmp_path / "t.json")])
    assert r.exit_code == 0, r.output
    assert "AUROC" in r.output and "graspgen" in r.output
    row = json.loads((tmp_path / "t.json").read_text())[0]
    # the served path (GraspEvaluator) agrees with the trainer's last validation on the same folder
    hist = ck["meta"]["history"][-1]
    assert abs(row["auroc"] - hist["auroc"]) < 1e-6 and abs(row["acc"] - hist["acc"]) < 1e-6
    # the planner-admissible subset: the grasps whose swept hand clears the table
    assert 0 < row["adm_n"] <= row["n"] and 0.0 <= row["adm_auroc"] <= 1.0
    # the diagnostics score the grasps as `equigq eval` does (sim.trainset.score_objects): the
    # same collision-free AUROC, every collision-free grasp once
    from bench.ranking_gap import score_rows
    from bench.shared_failures import calibration_rows
    from model.metrics import binarize, roc_auc

    sr = score_rows(toy_data, [str(run / "final.pt")] * 2)
    free = sr["collision"] < 0.5
    assert len(sr["q0"]) == row["n"] and np.array_equal(sr["q0"], sr["q1"]) and free.sum() == row["n_free"]
    assert roc_auc(binarize(sr["robustness"][free]), sr["q0"][free]) == pytest.approx(row["auroc_free"], abs=1e-9)
    assert sum(r["grasps"] for r in calibration_rows(run / "final.pt", toy_data)) == row["n_free"]
    # without the table the crops, hence the scores, change (the toy clouds hold a table)
    r = CliRunner().invoke(app, ["eval", "--weights", str(run / "final.pt"), "--data", str(toy_data), "--without-table",
                                 "--json", str(tmp_path / "nt.json")])
    assert r.exit_code == 0, r.output
    nt = json.loads((tmp_path / "nt.json").read_text())[0]
    assert nt["without_table"] and not row["without_table"] and nt["n"] == row["n"]
    assert nt["auroc"] != row["auroc"] or nt["acc"] != row["acc"]
    # bf16 scoring, as the service's EQUIGQ_PRECISION=bf16: the same grasps, scores within bf16's
    # rounding, the row says which precision made it
    r = CliRunner().invoke(app, ["eval", "--weights", str(run / "final.pt"), "--data", str(toy_data),
                                 "--precision", "bf16", "--json", str(tmp_path / "bf.json")])
    assert r.exit_code == 0, r.output
    bf = json.loads((tmp_path / "bf.json").read_text())[0]
    assert bf["precision"] == "bf16" and row["precision"] == "fp32" and bf["n"] == row["n"]
    assert abs(bf["auroc"] - row["auroc"]) < 0.05 and abs(bf["acc"] - row["acc"]) < 0.05
    r = CliRunner().invoke(app, ["eval", "--weights", str(run / "final.pt"), "--data", str(toy_data),
                                 "--precision", "fp16"])
    assert r.exit_code == 2 and "--precision" in r.output and "fp16" in r.output
    png = tmp_path / "map.png"
    r = CliRunner().invoke(app, ["eval", "map", "--weights", str(run / "final.pt"), "--out", str(png),
                                 "--grid", "9", "--gt-grid", "3", "--trials", "1"])
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    side = json.loads(png.with_suffix(".json").read_text())
    assert len(side["ground_truth"]) == 3 and len(side["predictions"]["graspgen"]) == 9
    assert set(side["rank_correlation"]) == {"graspgen"} and "Spearman" in r.output
    # a second map of the same grasp grid reuses the simulated ground truth; other trials do not
    r = CliRunner().invoke(app, ["eval", "map", "--weights", str(run / "final.pt"), "--out", str(png),
                                 "--grid", "9", "--gt-grid", "3", "--trials", "1"])
    assert r.exit_code == 0 and "ground truth reused" in r.output, r.output
    assert json.loads(png.with_suffix(".json").read_text())["ground_truth"] == side["ground_truth"]
    r = CliRunner().invoke(app, ["eval", "map", "--weights", str(run / "final.pt"), "--out", str(png),
                                 "--grid", "9", "--gt-grid", "3", "--trials", "2"])
    assert r.exit_code == 0 and "ground truth reused" not in r.output, r.output
    # two checkpoints of one model get one grid each, not one overwriting the other
    r = CliRunner().invoke(app, ["eval", "map", "--weights", str(run / "final.pt"), "--weights", str(run / "final.pt"),
                                 "--out", str(png), "--grid", "9", "--no-gt"])
    assert r.exit_code == 0, r.output
    keys = list(json.loads(png.with_suffix(".json").read_text())["predictions"])
    assert len(keys) == 2 and len(set(keys)) == 2 and all(k.startswith("graspgen ") for k in keys), keys
    # a household object: the default mixed set holds it (the map had looked it up in pybullet's)
    hid = "household/packed/Amicelli_800_tex"
    r = CliRunner().invoke(app, ["eval", "map", "--weights", str(run / "final.pt"), "--object-id", hid,
                                 "--out", str(tmp_path / "h.png"), "--grid", "5", "--no-gt"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "h.json").read_text())["object_id"] == hid
    r = CliRunner().invoke(app, ["eval", "map", "--weights", str(run / "final.pt"), "--object-id", "random_urdfs/nope",
                                 "--out", str(tmp_path / "x.png"), "--no-gt"])
    assert r.exit_code == 2 and "--object-id" in r.output and not (tmp_path / "x.png").exists()


def test_train_rejects_an_unknown_precision(toy_data, tmp_path):
    r = CliRunner().invoke(app, ["train", "--data", str(toy_data), "--out", str(tmp_path / "r"), "--precision", "fp16"])
    assert r.exit_code == 2 and "--precision" in r.output and "fp16" in r.output
    assert not (tmp_path / "r").exists()


def test_map_rank_correlation():
    from cli.evaluate import map_rank_correlation

    gt = np.array([[0.0, 0.2], [0.5, 1.0]])
    assert map_rank_correlation(gt * 0.3 + 0.1, gt) == pytest.approx(1.0)  # any monotone map ranks alike
    assert map_rank_correlation(1 - gt, gt) == pytest.approx(-1.0)
    assert np.isnan(map_rank_correlation(np.full(4, 0.5), gt))
    # one swapped pair of four: rho = 1 - 6 * 2 / (4 * 15) = 0.8
    assert map_rank_correlation(np.array([0.0, 0.5, 0.2, 1.0]), gt) == pytest.approx(0.8)


def test_panel_labels_are_distinct():
    from cli.evaluate import _panel_labels

    assert _panel_labels(["a", "b"], ["111111aa", "222222bb"]) == ["a", "b"]
    assert _panel_labels(["a", "a", "b"], ["111111aa", "222222bb", "333333cc"]) == ["a 111111", "a 222222", "b"]
    assert _panel_labels(["a", "a"], ["111111aa", "111111aa"]) == ["a 111111 #1", "a 111111 #2"]


def test_train_on_two_folders_sees_both_and_records_both(toy_data, cache_dir, tmp_path, monkeypatch):
    from model.train import TrainConfig, Trainer
    from model.config import get_config
    from sim.trainset import GraspTrainSet
    from tests.train.conftest import make_toy_dataset

    monkeypatch.setenv("EQUIGQ_CACHE", str(cache_dir))
    other = tmp_path / "other"
    other.mkdir()
    make_toy_dataset(other, cache_dir, seeds=(13,))
    common = ["--config", "graspgen", "--epochs", "0.2", "--n-points", "64", "--threads", "1", "--no-progress",
              "--precision", "fp32"]
    r = CliRunner().invoke(app, ["train", "--data", str(toy_data), "--data", str(other), "--out", str(tmp_path / "two"),
                                 *common])
    assert r.exit_code == 0, r.output
    n_a = len(GraspTrainSet(toy_data, 64, cache_dir=cache_dir).q)
    n_b = len(GraspTrainSet(other, 64, cache_dir=cache_dir).q)
    meta = torch.load(tmp_path / "two" / "final.pt", weights_only=True)["meta"]
    assert meta["data"]["n_grasps"] == n_a + n_b and f"train {n_a + n_b} grasps" in r.output
    assert meta["data"]["folder"] == [str(toy_data), str(other)]
    assert [f["folder"] for f in meta["data"]["folders"]] == [str(toy_data), str(other)]
    # one --data is the run it always was: the same weights, bit for bit, as the trainer on that folder
    r = CliRunner().invoke(app, ["train", "--data", str(toy_data), "--out", str(tmp_path / "one"), *common])
    assert r.exit_code == 0, r.output
    src = GraspTrainSet(toy_data, 64, 0.1, grasps_per_crop=32, crops_per_batch=8, augment=True, seed=0,
                        cache_dir=cache_dir)
    tr = Trainer(get_config("graspgen", n_points=64), TrainConfig(epochs=0.2, precision="fp32", seed=0, threads=1,
                                                                   lr_decay_every=0.2 / 25), src,
                 tmp_path / "direct", progress=False)
    tr.fit(resume=False)
    cli_sd = torch.load(tmp_path / "one" / "final.pt", weights_only=True)["state_dict"]
    direct_sd = torch.load(tmp_path / "direct" / "final.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(cli_sd[k], direct_sd[k]) for k in direct_sd)
    meta1 = torch.load(tmp_path / "one" / "final.pt", weights_only=True)["meta"]
    assert meta1["data"]["folder"] == str(toy_data) and "folders" not in meta1["data"]
    bad = CliRunner().invoke(app, ["train", "--data", str(toy_data), "--data", str(tmp_path / "missing"), "--out",
                                   str(tmp_path / "bad"), *common])
    assert bad.exit_code == 2 and "--data" in bad.output
    # --repeat: a budget in grasp samples counts the repeated folder's grasps as often as they are seen
    r = CliRunner().invoke(app, ["train", "--data", str(toy_data), "--repeat", "1", "--data", str(other), "--repeat",
                                 "3", "--out", str(tmp_path / "rep"), *common])
    assert r.exit_code == 0, r.output
    meta = torch.load(tmp_path / "rep" / "final.pt", weights_only=True)["meta"]
    assert meta["data"]["repeat"] == [1, 3] and meta["data"]["epoch_grasps"] == n_a + 3 * n_b
    assert f"({n_a + 3 * n_b} an epoch with --repeat [1, 3])" in r.output
    bad = CliRunner().invoke(app, ["train", "--data", str(toy_data), "--data", str(other), "--repeat", "2", "--out",
                                   str(tmp_path / "bad"), *common])
    assert bad.exit_code == 2 and "--repeat" in bad.output and "one count per folder" in bad.output


def test_init_starts_from_another_runs_weights_with_a_fresh_schedule(toy_data, cache_dir, tmp_path, monkeypatch):
    """--init: the new run starts from the given checkpoint's weights (at a vanishing lr they stay
    them, while a run without --init does not), its step count starts fresh, the source is
    recorded; a checkpoint of another config is refused naming --init."""
    monkeypatch.setenv("EQUIGQ_CACHE", str(cache_dir))
    base = ["train", "--config", "graspgen", "--data", str(toy_data), "--n-points", "64", "--threads", "1",
            "--no-progress"]
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "a"), "--epochs", "2", "--seed", "3"])
    assert r.exit_code == 0, r.output
    src = tmp_path / "a" / "final.pt"
    tiny = ["--epochs", "0.01", "--lr", "1e-12"]
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "b"), "--init", str(src)] + tiny)
    assert r.exit_code == 0, r.output
    fresh = CliRunner().invoke(app, base + ["--out", str(tmp_path / "c")] + tiny)
    assert fresh.exit_code == 0, fresh.output
    a, b, c = (torch.load(tmp_path / n / "final.pt", weights_only=False) for n in "abc")
    # parameters only: BatchNorm's running statistics move with every training batch, whatever the lr
    gap = lambda x, y: max(float((x["state_dict"][k].float() - y["state_dict"][k].float()).abs().max())  # noqa: E731
                           for k in x["state_dict"] if x["state_dict"][k].is_floating_point() and "running_" not in k)
    assert gap(a, b) < 1e-6 < 1e-3 < gap(a, c)
    assert b["meta"]["init_from"]["path"] == str(src) and b["meta"]["init_from"]["seen_grasps"] == a["meta"]["seen_grasps"]
    assert b["meta"]["seen_grasps"] < a["meta"]["seen_grasps"] and c["meta"]["init_from"] is None
    r = CliRunner().invoke(app, ["train", "--config", "pointnetgpd_light", "--data", str(toy_data), "--n-points", "64",
                                 "--threads", "1", "--no-progress", "--out", str(tmp_path / "d"), "--epochs", "0.01",
                                 "--init", str(src)])
    assert r.exit_code != 0 and "--init" in r.output and "another config" in r.output


def test_robustness_maps_summary_pairs_models_on_the_same_maps():
    from bench.robustness_maps import summarise

    maps = [{"rank_correlation": {"a": 0.2, "b": 0.5}}, {"rank_correlation": {"a": 0.4, "b": 0.5}},
            {"rank_correlation": {"a": float("nan"), "b": 0.8}}]
    s = summarise(maps, ["a", "b"])
    a, b = s["models"]["a"], s["models"]["b"]
    assert (a["n"], a["nan"], b["n"]) == (2, 1, 3)  # a constant grid's NaN is counted, not averaged
    assert a["mean"] == pytest.approx(0.3) and a["se"] == pytest.approx(0.1)
    assert b["mean"] == pytest.approx(0.6)
    # paired over the two maps both have: differences 0.3 and 0.1
    assert b["paired_n"] == 2 and b["paired_minus_ref"] == pytest.approx(0.2) and b["paired_se"] == pytest.approx(0.1)
    assert "paired_minus_ref" not in a and s["reference"] == "a"


def _short_equigqnet_run(toy_data, cache_dir, tmp_path, monkeypatch) -> tuple[list[str], Path]:
    """A paper-config EquiGQNet trained briefly into tmp_path/a: (the CLI's base args, its final.pt)."""
    monkeypatch.setenv("EQUIGQ_CACHE", str(cache_dir))
    base = ["train", "--config", "equigqnet", "--data", str(toy_data), "--n-points", "64", "--threads", "1",
            "--no-progress", "--epochs", "0.05"]
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "a")])
    assert r.exit_code == 0, r.output
    return base, tmp_path / "a" / "final.pt"


def test_pool_k_run_starts_from_a_full_pool_checkpoint(toy_data, cache_dir, tmp_path, monkeypatch):
    """--pool-k changes how MAF pools, not which weights exist: a full-pool EquiGQNet checkpoint
    starts (--init) a pooled run, whose checkpoint records pool_k; a K above the crop is refused
    naming --pool-k."""
    base, src = _short_equigqnet_run(toy_data, cache_dir, tmp_path, monkeypatch)
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "b"), "--init", str(src), "--pool-k", "16"])
    assert r.exit_code == 0, r.output
    b = torch.load(tmp_path / "b" / "final.pt", weights_only=False)
    assert b["config"]["pool_k"] == 16 and b["meta"]["init_from"]["path"] == str(src)
    assert torch.load(src, weights_only=False)["config"]["pool_k"] == 0
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "c"), "--pool-k", "100"])
    assert r.exit_code == 2 and "--pool-k" in r.output and "n_points=64" in r.output
    # --pool-metric: the same weights again, the choice recorded; an unknown one named
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "d"), "--init", str(src), "--pool-k", "16",
                                        "--pool-metric", "hand"])
    assert r.exit_code == 0, r.output
    assert torch.load(tmp_path / "d" / "final.pt", weights_only=False)["config"]["pool_metric"] == "hand"
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "e"), "--pool-k", "16", "--pool-metric", "cube"])
    assert r.exit_code == 2 and "--pool-metric" in r.output and "'cube'" in r.output
    # --point-local: grown from the same weights (recorded as widened), refused by name without --pool-k
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "f"), "--init", str(src), "--pool-k", "16",
                                        "--point-local"])
    assert r.exit_code == 0, r.output
    ck = torch.load(tmp_path / "f" / "final.pt", weights_only=False)
    assert ck["config"]["point_local"] and ck["state_dict"]["maf.mix.W_p"].shape[1] == 3
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "g"), "--point-local"])
    assert r.exit_code == 2 and "--point-local" in r.output and "pool_k=0" in r.output


def test_equiv_widths_run_widens_a_narrow_checkpoint(toy_data, cache_dir, tmp_path, monkeypatch):
    """--equiv-widths with --init from a one-channel EquiGQNet: the run starts from its weights
    widened (model.widen), its checkpoint records the widths and where they came from; malformed
    widths, or widths the other config fields do not fit, are refused naming --equiv-widths, and a
    narrower run from a wider checkpoint is refused naming --init."""
    base, src = _short_equigqnet_run(toy_data, cache_dir, tmp_path, monkeypatch)
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "b"), "--init", str(src), "--equiv-widths", "2,2,3,2"])
    assert r.exit_code == 0, r.output
    a, b = (torch.load(tmp_path / n / "final.pt", weights_only=False) for n in "ab")
    assert tuple(b["config"]["equiv_widths"]) == (2, 2, 3, 2) and tuple(a["config"]["equiv_widths"]) == (1, 1, 1, 1)
    assert b["meta"]["init_from"]["widened_from"] == {"equiv_widths": [1, 1, 1, 1], "point_hidden": 0, "point_local": False}
    assert b["state_dict"]["maf.mix.W_x.2"].shape == (63, 9)
    for bad in ("2,x,2,2", "2,0,2,2", "2,2"):
        r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "bad"), "--equiv-widths", bad])
        assert r.exit_code == 2 and "--equiv-widths" in r.output, (bad, r.output)
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "c"), "--init", str(tmp_path / "b" / "final.pt")])
    assert r.exit_code == 2 and "--init" in r.output and "another config" in r.output
    r = CliRunner().invoke(app, ["train", "--config", "pointnetgpd_light", "--data", str(toy_data), "--n-points", "64",
                                 "--no-progress", "--out", str(tmp_path / "d"), "--point-hidden", "8"])
    assert r.exit_code == 2 and "--point-hidden" in r.output


def test_average_is_the_mean_of_the_weights_with_batchnorm_re_estimated(toy_data, cache_dir, tmp_path, monkeypatch):
    """equigq average: every parameter is the mean of the checkpoints'; BatchNorm's running
    statistics are re-estimated on training batches (not copied from either); the output scores
    like a checkpoint; one checkpoint, or two of different models, are refused naming the argument."""
    monkeypatch.setenv("EQUIGQ_CACHE", str(cache_dir))
    base = ["train", "--config", "equigqnet", "--data", str(toy_data), "--n-points", "64", "--threads", "1",
            "--no-progress", "--epochs", "1"]
    for name, seed in (("a", 1), ("b", 2)):
        r = CliRunner().invoke(app, base + ["--out", str(tmp_path / name), "--seed", str(seed)])
        assert r.exit_code == 0, r.output
    paths = [str(tmp_path / n / "final.pt") for n in "ab"]
    out = tmp_path / "swa.pt"
    r = CliRunner().invoke(app, ["average", *paths, "--data", str(toy_data), "--out", str(out), "--bn-batches", "1",
                                 "--threads", "1", "--no-progress"])
    assert r.exit_code == 0, r.output
    a, b, s = (torch.load(p, weights_only=False) for p in (*paths, out))
    params = [k for k in s["state_dict"] if s["state_dict"][k].is_floating_point() and "running_" not in k]
    assert params and all(torch.allclose(s["state_dict"][k], (a["state_dict"][k] + b["state_dict"][k]) / 2, atol=1e-7)
                          for k in params)
    stats = [k for k in s["state_dict"] if k.endswith("running_var")]
    assert stats
    for k in stats:  # neither checkpoint's statistics nor their mean: estimated afresh
        for ref in (a["state_dict"][k], b["state_dict"][k], (a["state_dict"][k] + b["state_dict"][k]) / 2):
            assert not torch.allclose(s["state_dict"][k], ref)
    assert s["meta"]["swa"]["bn_batches"] == 1 and [x["path"] for x in s["meta"]["swa"]["sources"]] == paths
    from model.evaluator import GraspEvaluator

    ev = GraspEvaluator.load(out)
    assert ev.config.name == "equigqnet" and not ev.is_random_init
    r = CliRunner().invoke(app, ["average", paths[0], "--data", str(toy_data), "--out", str(tmp_path / "x.pt")])
    assert r.exit_code != 0 and "CHECKPOINTS" in r.output and "at least 2" in r.output
    r = CliRunner().invoke(app, ["train", "--config", "graspgen", "--data", str(toy_data), "--n-points", "64",
                                 "--threads", "1", "--no-progress", "--epochs", "0.01", "--out", str(tmp_path / "g")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["average", paths[0], str(tmp_path / "g" / "final.pt"), "--data", str(toy_data),
                                 "--out", str(tmp_path / "x.pt")])
    assert r.exit_code != 0 and "other parameters" in r.output
