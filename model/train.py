"""Training loop of the paper's "Training Details" (pure torch: no ``sim``, no ``service``).

Recipe (CONVENTIONS.md): AdamW, lr 1e-3 (the model config's ``lr``: GraspGen 1e-4), weight decay
1e-2, lr x 0.95 every 0.2 epoch, 5 epochs, ``L = BCE(q, q_gt soft) + BCE(c, c_gt)``, no
reweighting or resampling.

Data arrives as :class:`GraspBatch` from a :class:`BatchSource` (``sim.trainset`` builds them from
dataset shards): K centred crops and M grasps, each grasp pointing at its crop. Shared-encoding
networks encode each crop **once** per batch and gather the cached features per grasp (the
service's computation); re-encoding networks (early fusion (c), PointNetGPD) run
``forward_points`` on every grasp's copy of its crop.

Reproducibility: the global step alone fixes the lr, and the source materialises batch ``b`` of
epoch ``e`` from ``(seed, e, b)``, so a run killed and resumed from ``last.pt`` replays exactly
the batches an uninterrupted run would have seen.
"""
from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import platform
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Iterator, Protocol

import numpy as np
import torch
import torch.nn.functional as F

from model.config import ModelConfig
from model.metrics import table_iii
from model.network import build_network
from model.precision import native_bf16

__all__ = ["GraspBatch", "BatchSource", "TrainConfig", "Trainer", "plateaued", "grasp_loss", "batch_logits", "predict",
           "load_training_checkpoint", "read_checkpoint"]

log = logging.getLogger(__name__)


@dataclass
class GraspBatch:
    """K crops shared by M grasps. All arrays numpy; coordinates in metres, crop-centred."""

    points: np.ndarray  # (K, N, 3) float32, crop points minus the crop centre
    crop_index: np.ndarray  # (M,) int64, crop of each grasp
    R: np.ndarray  # (M, 3, 3) float32, T_world_grasp rotation
    t_rel: np.ndarray  # (M, 3) float32, grasp translation minus the crop centre
    q: np.ndarray  # (M,) float32, robustness in [0, 1] (soft target)
    c: np.ndarray  # (M,) float32, collision label in {0, 1}
    grasp_id: np.ndarray | None = None  # (M,) int64, row in the source dataset (evaluation bookkeeping)

    def __len__(self) -> int:
        return len(self.crop_index)


class BatchSource(Protocol):
    """What the trainer needs from a dataset (``sim.trainset.GraspTrainSet`` implements it)."""

    n_grasps: int

    def n_batches(self) -> int: ...

    def batch(self, epoch: int, index: int) -> GraspBatch: ...

    def describe(self) -> dict: ...


@dataclass(frozen=True)
class TrainConfig:
    #: passes over the training grasps (paper 5); fractional values end mid-epoch.
    epochs: float = 5.0
    #: initial lr; None = the model config's ``lr`` (the paper's per-model value).
    lr: float | None = None
    weight_decay: float = 1e-2  # paper
    lr_decay: float = 0.95  # paper: x0.95 ...
    lr_decay_every: float = 0.2  # ... every 0.2 epoch
    #: "bf16": autocast for the grasp-wise computation (shared encoders still encode in fp32,
    #: as the evaluator does, so the kNN graphs match inference); "fp32": no autocast.
    #: "auto": the faster of the two on the training device (``resolve_precision``); the
    #: Trainer holds the resolved value, which is what checkpoints record.
    precision: str = "auto"
    seed: int = 0
    #: torch intra-op threads (None = torch's default).
    threads: int | None = None
    #: wall-clock seconds between resumable checkpoints (plus one at every epoch end).
    checkpoint_every_s: float = 300.0
    log_every: int = 10
    #: evaluate on the validation source at every epoch end (when one is given).
    validate: bool = True
    #: validate every this many grasp samples instead of at epoch ends (long runs on small data
    #: want a curve finer than epochs; large data wants more than one point per epoch).
    val_every_grasps: int | None = None
    #: stop when validation loss has not improved by ``min_delta`` (relative) for this many
    #: validations in a row: the plateau. None: run the whole budget.
    patience: int | None = None
    min_delta: float = 1e-3
    #: keep every validated state as ``candidates/step-XXXXXXX.pt`` (weights only): what
    #: checkpoint selection by the cell suite chooses among.
    keep_candidates: bool = True

    def __post_init__(self) -> None:
        if self.epochs <= 0:
            raise ValueError(f"epochs: expected > 0, got {self.epochs}")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"precision: expected 'auto', 'bf16' or 'fp32', got {self.precision!r}")
        if not (0 < self.lr_decay <= 1) or self.lr_decay_every <= 0:
            raise ValueError("lr_decay must be in (0, 1] and lr_decay_every > 0")
        if self.val_every_grasps is not None and self.val_every_grasps < 1:
            raise ValueError(f"val_every_grasps: expected >= 1, got {self.val_every_grasps}")
        if self.patience is not None and self.patience < 1:
            raise ValueError(f"patience: expected >= 1, got {self.patience}")


def resolve_precision(precision: str, device: str | torch.device | None = None) -> tuple[str, str]:
    """("bf16" | "fp32", why) for a training ``precision`` of "bf16", "fp32" or "auto".

    "auto": bf16 on CUDA and on CPUs with bf16 in hardware (avx512_bf16 / AMX), fp32 elsewhere,
    where autocast emulates bf16 (EquiGQNet, 1 thread, AMD EPYC without AVX-512: 26 grasps/s
    in bf16 against 72 in fp32, same loss to 1e-3; MODEL_CARD.md "Training rates")."""
    if precision in ("bf16", "fp32"):
        return precision, "asked for"
    if precision != "auto":
        raise ValueError(f"precision: expected 'auto', 'bf16' or 'fp32', got {precision!r}")
    dev = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if dev.type == "cuda":
        return "bf16", "auto: CUDA"
    ok, why = native_bf16()
    return ("bf16" if ok else "fp32"), f"auto: {why}"


def plateaued(val_losses: list[float], patience: int | None, min_delta: float = 1e-3) -> bool:
    """True when the last ``patience`` validation losses all failed to beat the best one before
    them by a relative ``min_delta``."""
    if patience is None or len(val_losses) <= patience:
        return False
    best = min(val_losses[:-patience])
    return all(v > best * (1 - min_delta) for v in val_losses[-patience:])


def grasp_loss(logits: torch.Tensor, q: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``L = L_q + L_c`` (lambda = 1): BCE of the q logit against the soft robustness and of the
    c logit against the collision label. logits (M, 2) -> (L, L_q, L_c), means over grasps."""
    logits = logits.float()
    lq = F.binary_cross_entropy_with_logits(logits[:, 0], q)
    lc = F.binary_cross_entropy_with_logits(logits[:, 1], c)
    return lq + lc, lq, lc


def _autocast(device: torch.device, precision: str):
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def batch_logits(net: torch.nn.Module, cfg: ModelConfig, b: dict, precision: str = "fp32") -> torch.Tensor:
    """(M, 2) logits for a batch of tensors (see :func:`_to_tensors`).

    Shared encoding: ``encode`` runs once per crop (fp32), features are gathered per grasp;
    otherwise every grasp re-encodes its own copy of the crop."""
    dev = b["points"].device
    if cfg.shared_encoding:
        cache = net.encode(b["points"])
        with _autocast(dev, precision):
            return net.forward_cached([f.index_select(0, b["crop_index"]) for f in cache], b["R"], b["t_rel"])
    with _autocast(dev, precision):
        return net.forward_points(b["points"].index_select(0, b["crop_index"]), b["R"], b["t_rel"])


def _to_tensors(batch: GraspBatch, device: torch.device) -> dict:
    f = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(device)  # noqa: E731
    return {"points": f(batch.points), "crop_index": torch.from_numpy(batch.crop_index.astype(np.int64)).to(device),
            "R": f(batch.R), "t_rel": f(batch.t_rel), "q": f(batch.q), "c": f(batch.c)}


@torch.inference_mode()
def predict(net: torch.nn.Module, cfg: ModelConfig, src: BatchSource, device: str | torch.device = "cpu",
            precision: str = "fp32", progress: bool = False) -> dict:
    """Logits (M, 2), predicted (sigmoid) q, c and the labels for every grasp of ``src`` (epoch 0's batches; a
    validation source is deterministic). Returns numpy arrays ordered by ``grasp_id`` when known."""
    device = torch.device(device)
    was_training = net.training
    net.eval()
    lg, qg, cg, ids = [], [], [], []
    rng = range(src.n_batches())
    if progress:
        from tqdm import tqdm

        rng = tqdm(rng, desc=f"eval {cfg.name}", unit="batch", leave=False)
    try:
        for i in rng:
            b = src.batch(0, i)
            lg.append(batch_logits(net, cfg, _to_tensors(b, device), precision).float().cpu().numpy())
            qg.append(b.q)
            cg.append(b.c)
            ids.append(b.grasp_id if b.grasp_id is not None else np.full(len(b), -1))
    finally:
        net.train(was_training)
    res = {k: np.concatenate(v) if v else np.zeros((0, 2) if k == "logits" else 0, np.float32) for k, v in
           dict(logits=lg, q_gt=qg, c_gt=cg, grasp_id=ids).items()}
    prob = 1.0 / (1.0 + np.exp(-res["logits"].astype(np.float64)))
    res["q_pred"], res["c_pred"] = prob[:, 0].astype(np.float32), prob[:, 1].astype(np.float32)
    if len(res["grasp_id"]) and res["grasp_id"].min() >= 0:
        order = np.argsort(res["grasp_id"], kind="stable")
        res = {k: v[order] for k, v in res.items()}
    return res


def _machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "torch": torch.__version__, "threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def load_training_checkpoint(path: str | Path) -> dict:
    return torch.load(Path(path), map_location="cpu", weights_only=True)


def read_checkpoint(path: str | Path, arg: str) -> tuple[ModelConfig, dict, str, dict]:
    """(config, state_dict, weights_id, meta) of a checkpoint file, read once (hashed and loaded
    from the same bytes); an unreadable file is a ``ValueError`` naming the argument ``arg``."""
    import hashlib

    path = Path(path)
    try:
        blob = path.read_bytes()
        ck = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=False)
        return (ModelConfig.from_dict(ck["config"]), ck["state_dict"], hashlib.sha256(blob).hexdigest()[:12],
                ck.get("meta") or {})
    except (OSError, KeyError, TypeError, ValueError, RuntimeError, EOFError) as e:
        raise ValueError(f"{arg}: {path} is not a readable checkpoint ({e})") from e


class Trainer:
    """One training run in ``out``: ``last.pt`` (resumable), ``final.pt`` (weights only, the
    evaluator's format), ``log.jsonl`` (per logged step), ``metrics.jsonl`` (per validation)."""

    def __init__(self, model_cfg: ModelConfig, train_cfg: TrainConfig, train_src: BatchSource, out: str | Path,
                 val_src: BatchSource | None = None, device: str | None = None, progress: bool = True) -> None:
        self.cfg, self.tc = model_cfg, train_cfg
        self.train_src, self.val_src = train_src, val_src
        self.out = Path(out)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.tc = train_cfg = replace(train_cfg, precision=resolve_precision(train_cfg.precision, self.device)[0])
        self.progress = progress
        if train_cfg.threads:
            torch.set_num_threads(train_cfg.threads)
        torch.manual_seed(train_cfg.seed)
        np.random.seed(train_cfg.seed)
        self.net = build_network(model_cfg).to(self.device)
        self.base_lr = train_cfg.lr if train_cfg.lr is not None else model_cfg.lr
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=self.base_lr, weight_decay=train_cfg.weight_decay)
        self.steps_per_epoch = train_src.n_batches()
        if self.steps_per_epoch < 1:
            raise ValueError("train_src: no batches (empty dataset?)")
        self.total_steps = max(1, round(train_cfg.epochs * self.steps_per_epoch))
        self.decay_steps = max(1, round(train_cfg.lr_decay_every * self.steps_per_epoch))
        self.step = 0
        self.seen_grasps = 0
        self.train_seconds = 0.0
        self.history: list[dict] = []
        self.stop_reason: str | None = None
        self.init_from: dict | None = None  # the checkpoint the weights started from (fine-tuning)
        #: where a resumed run changed precision: [{"step", "seen_grasps", "from", "to", "machine"}]
        self.precision_switches: list[dict] = []

    # -- schedule ---------------------------------------------------------------------------------
    def lr_at(self, step: int) -> float:
        """Step-wise decay: ``lr0 * 0.95 ** floor(step / (0.2 epoch))``."""
        return self.base_lr * self.tc.lr_decay ** (step // self.decay_steps)

    # -- checkpoints ------------------------------------------------------------------------------
    def _meta(self) -> dict:
        return {"train_config": asdict(self.tc), "base_lr": self.base_lr, "step": self.step,
                "total_steps": self.total_steps, "steps_per_epoch": self.steps_per_epoch,
                "epochs_done": self.step / self.steps_per_epoch, "seen_grasps": self.seen_grasps,
                "train_seconds": round(self.train_seconds, 1), "stop_reason": self.stop_reason,
                "data": self.train_src.describe(),
                "val_data": self.val_src.describe() if self.val_src is not None else None,
                "machine": _machine(), "history": self.history, "init_from": self.init_from,
                "precision_switches": self.precision_switches}

    def save(self, path: str | Path, resumable: bool = True) -> Path:
        """``{"config", "state_dict", "meta"}`` (loads with ``GraspEvaluator.from_checkpoint``);
        ``resumable`` adds ``"train"``: optimizer, step and RNG states."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        blob = {"config": self.cfg.to_dict(), "state_dict": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
                "meta": json.loads(json.dumps(self._meta()))}
        if resumable:
            blob["train"] = {"optimizer": self.opt.state_dict(), "step": self.step, "seen_grasps": self.seen_grasps,
                             "train_seconds": self.train_seconds, "torch_rng": torch.get_rng_state()}
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        torch.save(blob, tmp)
        os.replace(tmp, path)  # a kill mid-write never leaves a truncated last.pt
        return path

    def init_weights(self, path: str | Path) -> None:
        """Start from another run's weights (fine-tuning): the network's parameters only; the
        optimizer, schedule, step count and RNG start fresh. The checkpoint must hold the same
        parameters (this config, points per crop included, but for ``ModelConfig.WEIGHT_NEUTRAL``
        fields such as ``pool_k``), so that its weights mean the same thing here -- or be this
        config with fewer retained equivariant channels or without its point-wise layer or
        ``point_local``, which
        ``model.widen`` grows without changing what the network computes (recorded as
        ``widened_from``)."""
        from model.widen import can_widen, widen_state

        path = Path(path)
        cfg, state, wid, meta = read_checkpoint(path, "init")
        widened = None
        if not cfg.same_parameters(self.cfg):
            if not can_widen(cfg, self.cfg):
                raise ValueError(f"init: {path} holds model {cfg.name!r} with another config than {self.cfg.name!r}")
            state = widen_state(state, cfg, self.cfg, seed=self.tc.seed)
            widened = {"equiv_widths": list(cfg.equiv_widths), "point_hidden": cfg.point_hidden,
                       "point_local": cfg.point_local}
        self.net.load_state_dict(state)
        self.init_from = {"path": str(path), "weights_id": wid, "seen_grasps": int(meta.get("seen_grasps", 0) or 0)}
        if widened is not None:
            self.init_from["widened_from"] = widened

    def resume(self, path: str | Path) -> None:
        ck = load_training_checkpoint(path)
        if ModelConfig.from_dict(ck["config"]) != self.cfg:
            raise ValueError(f"resume: {path} holds model {ck['config']['name']!r} with another config")
        saved_tc = ck["meta"]["train_config"]
        # precision may change on resume: it is how this machine computes the same recipe (bf16
        # autocast is emulated, ~3x slower than fp32, on CPUs without avx512_bf16 / AMX), not
        # the recipe; the switch is recorded so that the run says which steps ran how
        for k in ("seed", "lr", "weight_decay", "lr_decay", "lr_decay_every"):
            if saved_tc.get(k) != getattr(self.tc, k):
                raise ValueError(f"resume: {path} was trained with {k}={saved_tc.get(k)!r}, not {getattr(self.tc, k)!r}")
        if ck["meta"]["steps_per_epoch"] != self.steps_per_epoch:
            raise ValueError(f"resume: {path} had {ck['meta']['steps_per_epoch']} batches per epoch, "
                             f"this data gives {self.steps_per_epoch} (different data or batching)")
        self.net.load_state_dict(ck["state_dict"])
        self.opt.load_state_dict(ck["train"]["optimizer"])
        self.step = int(ck["train"]["step"])
        self.seen_grasps = int(ck["train"]["seen_grasps"])
        self.train_seconds = float(ck["train"]["train_seconds"])
        torch.set_rng_state(ck["train"]["torch_rng"])
        self.history = list(ck["meta"].get("history", []))
        self.init_from = ck["meta"].get("init_from")
        self.stop_reason = ck["meta"].get("stop_reason")
        self.precision_switches = list(ck["meta"].get("precision_switches", []))
        if saved_tc.get("precision") != self.tc.precision:
            self.precision_switches.append({"step": self.step, "seen_grasps": self.seen_grasps,
                                            "from": saved_tc.get("precision"), "to": self.tc.precision,
                                            "native_bf16": native_bf16()[1]})
            log.warning("resume: %s was trained with precision %s; continuing in %s from step %d",
                        path, saved_tc.get("precision"), self.tc.precision, self.step)
        log.info("resumed %s at step %d / %d", path, self.step, self.total_steps)

    # -- loop -------------------------------------------------------------------------------------
    def train_step(self, batch: GraspBatch) -> dict:
        self.net.train()
        for g in self.opt.param_groups:
            g["lr"] = self.lr_at(self.step)
        b = _to_tensors(batch, self.device)
        loss, lq, lc = grasp_loss(batch_logits(self.net, self.cfg, b, self.tc.precision), b["q"], b["c"])
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1
        self.seen_grasps += len(batch)
        return {"loss": loss.item(), "loss_q": lq.item(), "loss_c": lc.item()}

    def validate(self) -> dict | None:
        if self.val_src is None:
            return None
        t0 = time.perf_counter()
        p = predict(self.net, self.cfg, self.val_src, self.device, "fp32")
        m = table_iii(p["q_pred"], p["q_gt"], p["c_pred"], p["c_gt"])
        loss = grasp_loss(torch.from_numpy(p["logits"]), torch.from_numpy(p["q_gt"]).float(),
                          torch.from_numpy(p["c_gt"]).float())[0]
        m.update(step=self.step, epoch=round(self.step / self.steps_per_epoch, 3), val_loss=float(loss),
                 seconds=round(time.perf_counter() - t0, 1))
        return m

    def _validation_due(self, epoch_end: bool, seen_before: int) -> bool:
        if not self.tc.validate or self.val_src is None:
            return False
        n = self.tc.val_every_grasps
        if n is None:
            return epoch_end
        return self.seen_grasps // n > seen_before // n or self.step == self.total_steps

    def _record_validation(self, bar) -> None:
        m = self.validate()
        m["seen_grasps"] = self.seen_grasps
        m["train_seconds"] = round(self.train_seconds, 1)
        self.history.append(m)
        with open(self.out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(m) + "\n")
        if self.tc.keep_candidates:
            self.save(self.out / "candidates" / f"step-{self.step:07d}.pt", resumable=False)
        msg = (f"{self.cfg.name} step {self.step} ({m['epoch']:.2f} ep, {self.seen_grasps:,} grasps): val loss "
               f"{m['val_loss']:.4f} acc {m['acc']:.4f} AP {m['ap']:.4f} AUROC {m['auroc']:.4f} "
               f"coll-acc {m['coll_acc']:.4f}")
        (bar.write if bar is not None else print)(msg)
        if plateaued([h["val_loss"] for h in self.history], self.tc.patience, self.tc.min_delta):
            self.stop_reason = f"plateau: no val-loss gain of {self.tc.min_delta:g} in {self.tc.patience} validations"
            (bar.write if bar is not None else print)(f"{self.cfg.name}: {self.stop_reason}; stopping")

    def fit(self, resume: bool = True) -> dict:
        """Train to ``total_steps`` or to a validation plateau (resuming from ``out/last.pt`` when
        present); returns the final meta (history of validations included) and writes ``final.pt``."""
        self.out.mkdir(parents=True, exist_ok=True)
        last = self.out / "last.pt"
        if resume and last.exists():
            self.resume(last)
        logf = open(self.out / "log.jsonl", "a")
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=self.total_steps, initial=self.step, unit="step", desc=self.cfg.name, smoothing=0.1,
                       dynamic_ncols=True)
        last_ckpt = time.time()
        ema, t_win, g_win = None, time.perf_counter(), 0
        try:
            while self.step < self.total_steps and self.stop_reason is None:
                epoch, index = divmod(self.step, self.steps_per_epoch)
                t0 = time.perf_counter()
                seen_before = self.seen_grasps
                batch = self.train_src.batch(epoch, index)
                r = self.train_step(batch)
                self.train_seconds += time.perf_counter() - t0
                g_win += len(batch)
                ema = r["loss"] if ema is None else 0.9 * ema + 0.1 * r["loss"]
                if self.step % self.tc.log_every == 0 or self.step == self.total_steps:
                    gps = g_win / max(time.perf_counter() - t_win, 1e-9)
                    rec = {"step": self.step, "epoch": round(self.step / self.steps_per_epoch, 4),
                           "lr": self.lr_at(self.step - 1), **r, "loss_ema": ema, "grasps_per_s": round(gps, 1),
                           "seen_grasps": self.seen_grasps, "train_seconds": round(self.train_seconds, 1)}
                    logf.write(json.dumps(rec) + "\n")
                    logf.flush()
                    t_win, g_win = time.perf_counter(), 0
                    if bar is not None:
                        bar.set_postfix(loss=f"{ema:.4f}", lr=f"{rec['lr']:.2e}", gps=f"{gps:.0f}")
                if bar is not None:
                    bar.update(1)
                epoch_end = self.step % self.steps_per_epoch == 0 or self.step == self.total_steps
                validated = self._validation_due(epoch_end, seen_before)
                if validated:
                    self._record_validation(bar)
                if epoch_end or validated or time.time() - last_ckpt > self.tc.checkpoint_every_s:
                    self.save(last)
                    last_ckpt = time.time()
        finally:
            logf.close()
            if bar is not None:
                bar.close()
        self.save(last)
        self.save(self.out / "final.pt", resumable=False)
        return self._meta()

