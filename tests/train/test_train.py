"""The training loop on a real (small) dataset folder: loss goes down, checkpoints reload to the
same scores, a killed-and-resumed run equals an uninterrupted one, the lr follows the paper."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from model.config import get_config
from model.evaluator import GraspEvaluator
from model.train import TrainConfig, Trainer, grasp_loss, plateaued, predict, resolve_precision
from sim.trainset import GraspTrainSet

N_POINTS = 64  # k = 20 neighbours still fit; keeps the suite fast on two cores


def _sources(toy_data, cache_dir, cfg, seed=0):
    train = GraspTrainSet(toy_data, cfg.n_points, cfg.crop_radius, grasps_per_crop=16, crops_per_batch=4,
                          seed=seed, cache_dir=cache_dir)
    fixed = GraspTrainSet(toy_data, cfg.n_points, cfg.crop_radius, grasps_per_crop=64, crops_per_batch=4,
                          augment=False, cache_dir=cache_dir)
    return train, fixed


def _loss(net, cfg, src) -> float:
    p = predict(net, cfg, src)
    return float(grasp_loss(torch.from_numpy(p["logits"]), torch.from_numpy(p["q_gt"]), torch.from_numpy(p["c_gt"]))[0])


# PointNetGPD sees only the crop points in its closing region; since the clouds hold the table
# (issue 12), 64 crop points leave few object points there, and on this toy set it needs ~10
# epochs to drop the loss by 20 % (measured: x0.98 after 6, x0.52 after 10, x0.39 after 12).
@pytest.mark.parametrize("name, epochs", [("equigqnet", 6), ("early_fusion_c", 4), ("pointnetgpd_light", 12),
                                          ("pointnetgpd_published", 12), ("graspgen", 6)])
def test_tiny_training_run_reduces_the_loss(toy_data, cache_dir, tmp_path, name, epochs):
    # The published PointNetGPD draws 750 closing-region points; from a 64-point crop any 750 are
    # cyclic repeats of at most 64, which max-pool to the same features as those 64, at 1/12 the cost
    # (299-328 s of the suite's run time on 2 cores otherwise).
    over = {"gpd_points": N_POINTS} if name == "pointnetgpd_published" else {}
    cfg = get_config(name, n_points=N_POINTS, **over)
    train, fixed = _sources(toy_data, cache_dir, cfg)
    assert 150 <= train.n_grasps <= 600  # "a few hundred grasps"
    tr = Trainer(cfg, TrainConfig(epochs=epochs, lr=1e-3, checkpoint_every_s=1e9), train, tmp_path / name,
                 val_src=fixed, progress=False)
    before = _loss(tr.net, cfg, fixed)
    meta = tr.fit()
    after = _loss(tr.net, cfg, fixed)
    assert after < 0.8 * before, (before, after)
    assert meta["seen_grasps"] == epochs * train.n_grasps  # every grasp once per epoch
    assert len(meta["history"]) == epochs and meta["history"][-1]["val_loss"] == pytest.approx(after, rel=1e-5)
    assert (tmp_path / name / "final.pt").exists() and (tmp_path / name / "log.jsonl").read_text()


def test_checkpoint_reloads_to_identical_scores(toy_data, cache_dir, tmp_path):
    cfg = get_config("equigqnet", n_points=N_POINTS)
    train, fixed = _sources(toy_data, cache_dir, cfg)
    tr = Trainer(cfg, TrainConfig(epochs=1), train, tmp_path, progress=False)
    tr.fit()
    live = GraspEvaluator(tr.net, cfg, "live")
    loaded = GraspEvaluator.load(tmp_path / "final.pt")
    assert loaded.config == cfg and not loaded.is_random_init
    pts, ctr = fixed.object_cloud(0)
    rows = fixed.objects[0].grasps
    a = live.score(live.encode(pts, ctr[None]), fixed.R[rows], fixed.t[rows], crop=0)
    b = loaded.score(loaded.encode(pts, ctr[None]), fixed.R[rows], fixed.t[rows], crop=0)
    np.testing.assert_array_equal(a.logits, b.logits)
    # the trainer's own batched path gives the served scores too (same crop, same net)
    p = predict(loaded.net, cfg, fixed)
    np.testing.assert_allclose(p["logits"][: len(rows)], a.logits, atol=1e-5)
    ck = torch.load(tmp_path / "final.pt", weights_only=True)
    assert set(ck) == {"config", "state_dict", "meta"}  # the shipped format: no optimizer state
    assert "train" in torch.load(tmp_path / "last.pt", weights_only=True)


def test_resumed_run_equals_uninterrupted_run(toy_data, cache_dir, tmp_path):
    cfg = get_config("graspgen", n_points=N_POINTS)
    train, _ = _sources(toy_data, cache_dir, cfg, seed=3)
    tc = dict(lr=1e-3, seed=3, checkpoint_every_s=1e9)
    full = Trainer(cfg, TrainConfig(epochs=2, **tc), train, tmp_path / "full", progress=False)
    full.fit()
    part = Trainer(cfg, TrainConfig(epochs=0.5, **tc), train, tmp_path / "part", progress=False)
    part.fit()  # "killed" mid-epoch 0
    rest = Trainer(cfg, TrainConfig(epochs=2, **tc), train, tmp_path / "part", progress=False)
    rest.fit()
    assert rest.step == full.step
    for k, v in full.net.state_dict().items():
        assert torch.equal(v, rest.net.state_dict()[k]), k
    with pytest.raises(ValueError, match="seed"):
        Trainer(cfg, TrainConfig(epochs=3, lr=1e-3, seed=4), train, tmp_path / "part", progress=False).fit()


def test_resume_may_change_precision_and_records_where(toy_data, cache_dir, tmp_path):
    """A run started on an AMX machine in bf16 continues in fp32 on a CPU that emulates bf16:
    the step count and schedule carry on, and the checkpoint says from which step it ran how."""
    cfg = get_config("graspgen", n_points=N_POINTS)
    train, _ = _sources(toy_data, cache_dir, cfg, seed=3)
    tc = dict(lr=1e-3, seed=3, checkpoint_every_s=1e9)
    part = Trainer(cfg, TrainConfig(epochs=0.5, precision="bf16", **tc), train, tmp_path / "run", progress=False)
    part.fit()
    stopped_at, seen = part.step, part.seen_grasps
    rest = Trainer(cfg, TrainConfig(epochs=1, precision="fp32", **tc), train, tmp_path / "run", progress=False)
    meta = rest.fit()
    assert rest.step == rest.total_steps > stopped_at
    assert meta["seen_grasps"] == train.n_grasps
    sw = meta["precision_switches"]
    assert [(s["step"], s["seen_grasps"], s["from"], s["to"]) for s in sw] == [(stopped_at, seen, "bf16", "fp32")]
    assert torch.load(tmp_path / "run" / "final.pt", weights_only=True)["meta"]["precision_switches"] == sw
    assert meta["train_config"]["precision"] == "fp32"


def test_resolve_precision(monkeypatch):
    import model.train as mt

    assert resolve_precision("fp32") == ("fp32", "asked for")
    assert resolve_precision("bf16", "cpu") == ("bf16", "asked for")
    monkeypatch.setattr(mt, "native_bf16", lambda: (False, "/proc/cpuinfo flags: no avx512_bf16"))
    assert resolve_precision("auto", "cpu") == ("fp32", "auto: /proc/cpuinfo flags: no avx512_bf16")
    monkeypatch.setattr(mt, "native_bf16", lambda: (True, "torch.cpu._is_amx_tile_supported()=True"))
    assert resolve_precision("auto", "cpu")[0] == "bf16"
    with pytest.raises(ValueError, match="precision"):
        resolve_precision("fp16")
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="fp16")


def test_trainer_resolves_auto_precision(toy_data, cache_dir, tmp_path, monkeypatch):
    import model.train as mt

    cfg = get_config("graspgen", n_points=N_POINTS)
    train, _ = _sources(toy_data, cache_dir, cfg)
    assert TrainConfig().precision == "auto"
    for native, want in ((False, "fp32"), (True, "bf16")):
        monkeypatch.setattr(mt, "native_bf16", lambda n=native: (n, "test"))
        tr = Trainer(cfg, TrainConfig(epochs=0.1), train, tmp_path / want, progress=False, device="cpu")
        assert tr.tc.precision == want
        tr.fit()
        assert torch.load(tmp_path / want / "last.pt", weights_only=True)["meta"]["train_config"]["precision"] == want


def test_lr_decays_by_0p95_every_fifth_of_an_epoch(toy_data, cache_dir, tmp_path):
    cfg = get_config("graspgen", n_points=N_POINTS)
    train, _ = _sources(toy_data, cache_dir, cfg)
    tr = Trainer(cfg, TrainConfig(), train, tmp_path, progress=False)
    assert tr.base_lr == 1e-4  # GraspGen's own lr (the paper's note); the others 1e-3
    assert Trainer(get_config("equigqnet", n_points=N_POINTS), TrainConfig(), train, tmp_path,
                   progress=False).base_lr == 1e-3
    d = tr.decay_steps
    assert d == max(1, round(0.2 * tr.steps_per_epoch))
    assert tr.lr_at(0) == tr.lr_at(d - 1) == pytest.approx(1e-4)
    assert tr.lr_at(d) == pytest.approx(0.95e-4)
    assert tr.lr_at(5 * d) == pytest.approx(1e-4 * 0.95 ** 5)
    assert tr.total_steps == 5 * tr.steps_per_epoch
    opt = tr.opt.param_groups[0]
    assert opt["weight_decay"] == 1e-2 and isinstance(tr.opt, torch.optim.AdamW)


def test_plateau_rule():
    assert not plateaued([1.0, 0.9, 0.8], patience=2)
    assert not plateaued([1.0, 0.9, 0.95, 0.85], patience=2)  # the last one is a new best
    assert plateaued([1.0, 0.9, 0.95, 0.9], patience=2)  # 0.9 does not beat 0.9 by 0.1 %
    assert not plateaued([1.0, 0.9, 0.95, 0.899], patience=2, min_delta=1e-3)  # beats 0.9 * 0.999
    assert not plateaued([1.0, 0.9, 0.95, 0.96], patience=None)
    assert not plateaued([0.9, 0.95], patience=2)  # nothing to compare against yet


def test_validation_every_n_grasps_keeps_candidates_and_stops_on_a_plateau(toy_data, cache_dir, tmp_path):
    cfg = get_config("graspgen", n_points=N_POINTS)
    train, fixed = _sources(toy_data, cache_dir, cfg)
    every = train.n_grasps // 3
    # lr 0 cannot improve anything: the loss stays flat, so patience 2 stops after 3 validations
    tc = TrainConfig(epochs=4, lr=0.0, val_every_grasps=every, patience=2, checkpoint_every_s=1e9)
    meta = Trainer(cfg, tc, train, tmp_path / "flat", val_src=fixed, progress=False).fit()
    flat_step = meta["step"]
    assert meta["stop_reason"] and meta["stop_reason"].startswith("plateau")
    assert len(meta["history"]) == 3
    seen = [h["seen_grasps"] for h in meta["history"]]
    assert all(b > a for a, b in zip(seen, seen[1:])) and all(s // every == i + 1 for i, s in enumerate(seen))
    cands = sorted((tmp_path / "flat" / "candidates").glob("step-*.pt"))
    assert [int(c.stem.split("-")[1]) for c in cands] == [h["step"] for h in meta["history"]]
    assert meta["seen_grasps"] < 4 * train.n_grasps
    # without patience the whole budget runs, one candidate per validation
    tc = TrainConfig(epochs=2, lr=1e-3, val_every_grasps=every, checkpoint_every_s=1e9)
    meta = Trainer(cfg, tc, train, tmp_path / "learn", val_src=fixed, progress=False).fit()
    assert meta["seen_grasps"] == 2 * train.n_grasps
    assert len(meta["history"]) == len(list((tmp_path / "learn" / "candidates").glob("step-*.pt")))
    # resuming a stopped run does not train further
    again = Trainer(cfg, TrainConfig(epochs=4, lr=0.0, val_every_grasps=every, patience=2, checkpoint_every_s=1e9),
                    train, tmp_path / "flat", val_src=fixed, progress=False).fit()
    assert again["step"] == flat_step and len(again["history"]) == 3
