"""The in-process API: encode a cloud's crops once, score any number of grasps against them.

```python
from model import GraspEvaluator
ev = GraspEvaluator.load()                           # default weights, or seeded random init
enc = ev.encode(points, centers)                     # (N,3), (K,3) -> EncodedCrops
out = ev.score(enc, rotations, translations, crop)   # (M,3,3), (M,3), (M,) -> ScoreResult
ref = ev.score_reencode(points, centers, rotations, translations, crop)
```

Torch is called from the calling thread; callers that serve many clients (the service) own one
worker thread that makes every call.
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from model.config import ModelConfig, get_config
from model.crop import make_crops
from model.network import build_network
from model.pose import check_rotations, check_translations

__all__ = ["GraspEvaluator", "EncodedCrops", "ScoreResult", "WEIGHTS_DIR"]

log = logging.getLogger(__name__)

#: shipped checkpoints, ``<config name>.pt``.
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
#: floats of the largest intermediate per chunk (~128 MiB fp32): keeps 10,000-pose calls in memory.
_CHUNK_FLOATS = 1 << 25
#: activations per chunk of the shared scoring path: for EquiGQNet 8 grasps x 1,024 points x 512
#: (8 MiB bf16) stay in cache between the projection GEMM and the max pool (measured here: 2-3x
#: the throughput of 64-grasp chunks); light late-fusion heads get thousands of grasps per chunk.
_SHARED_CHUNK_FLOATS = 1 << 22


def _encode_chunk(cfg: ModelConfig) -> int:
    """Crops per encoder pass: bounds the (B, N, k, channels, 3) edge tensors to ~_CHUNK_FLOATS."""
    return max(1, _CHUNK_FLOATS // (cfg.n_points * cfg.k * 64))


@dataclass
class EncodedCrops:
    """Per-crop cache produced by :meth:`GraspEvaluator.encode`."""

    centers: np.ndarray  # (K, 3) float32, world frame
    points: np.ndarray  # (K, n_points, 3) float32, centred crop points (p - c_k)
    n_raw: np.ndarray  # (K,) int64, points within r_c before resampling
    features: list[torch.Tensor] = field(default_factory=list, repr=False)  # per level, leading dim K
    config_name: str = ""
    encode_s: float = 0.0

    def __len__(self) -> int:
        return len(self.centers)

    @property
    def nbytes(self) -> int:
        return int(self.points.nbytes + self.centers.nbytes + sum(f.numel() * f.element_size() for f in self.features))


@dataclass
class ScoreResult:
    """Scores in request order: robustness q, collision probability c, ranking score q (1 - c)."""

    quality: np.ndarray  # (M,) float32
    collision: np.ndarray  # (M,) float32
    score: np.ndarray  # (M,) float32
    logits: np.ndarray = field(default=None, repr=False)  # (M, 2) float32 pre-sigmoid (q, c)

    def __len__(self) -> int:
        return len(self.quality)


def _crop_indices(crop, enc: EncodedCrops, t: np.ndarray) -> np.ndarray:
    """None -> nearest crop centre per grasp; int -> all grasps; (M,) ints -> as given."""
    k, m = len(enc), len(t)
    if crop is None:
        d = ((t[:, None, :] - enc.centers[None]) ** 2).sum(-1)
        return d.argmin(1)
    idx = np.asarray(crop)
    if idx.ndim == 0:
        idx = np.full(m, idx)
    if idx.ndim != 1 or len(idx) != m:
        raise ValueError(f"crop: expected an int or {m} indices (one per pose), got shape {tuple(np.shape(crop))}")
    if not np.issubdtype(idx.dtype, np.integer):
        if not np.all(np.isfinite(idx)) or not np.all(idx == np.round(idx)):
            raise ValueError("crop: indices must be integers")
        idx = idx.astype(np.int64)
    bad = np.flatnonzero((idx < 0) | (idx >= k))
    if bad.size:
        raise ValueError(f"crop[{int(bad[0])}]: index {int(idx[bad[0]])} out of range for {k} crop(s)")
    return idx.astype(np.int64)


class GraspEvaluator:
    """A grasp-quality network with its crop preprocessing, ready for inference."""

    def __init__(self, net: torch.nn.Module, cfg: ModelConfig, weights_id: str, *, device: str | torch.device = "cpu",
                 precision: str = "fp32") -> None:
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision: expected 'fp32' or 'bf16', got {precision!r}")
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.config = cfg
        self.weights_id = weights_id
        self.precision = precision

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def load(cls, path_or_name: str | Path | None = None, *, config: str | ModelConfig | None = None, seed: int = 0,
             device: str | None = None, precision: str = "fp32", random_init: bool = False) -> "GraspEvaluator":
        """A checkpoint file, or a config name whose shipped weights (``model/weights/<name>.pt``)
        are loaded when they exist; otherwise a seeded random initialisation (logged as such)."""
        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        if path_or_name is not None and Path(path_or_name).suffix in (".pt", ".pth"):
            return cls.from_checkpoint(path_or_name, device=device, precision=precision)
        name = str(path_or_name) if path_or_name is not None else None
        cfg = get_config(config if config is not None else (name or "equigqnet"))
        default = WEIGHTS_DIR / f"{cfg.name}.pt"
        if not random_init and default.exists() and (config is None or isinstance(config, str)):
            return cls.from_checkpoint(default, device=device, precision=precision)
        torch.manual_seed(seed)
        net = build_network(cfg)
        log.warning("model %s: RANDOM INITIALISATION (seed=%d) -- scores are meaningless until trained weights exist",
                    cfg.name, seed)
        return cls(net, cfg, f"random-init(seed={seed})", device=device, precision=precision)

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device: str = "cpu", precision: str = "fp32") -> "GraspEvaluator":
        path = Path(path)
        if not path.exists():
            raise ValueError(f"path_or_name: checkpoint {str(path)!r} does not exist")
        blob = path.read_bytes()
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        cfg = ModelConfig.from_dict(ckpt["config"])
        net = build_network(cfg)
        net.load_state_dict(ckpt["state_dict"])
        return cls(net, cfg, hashlib.sha256(blob).hexdigest()[:12], device=device, precision=precision)

    def save(self, path: str | Path, **meta) -> Path:
        """Write ``{"config", "state_dict", "meta"}``; the config rebuilds the network on load."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"config": self.config.to_dict(), "state_dict": self.net.state_dict(), "meta": meta}, path)
        return path

    # -- properties -----------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.config.name

    @property
    def is_random_init(self) -> bool:
        return self.weights_id.startswith("random-init")

    @property
    def crop_radius(self) -> float:
        return self.config.crop_radius

    @property
    def n_points(self) -> int:
        return self.config.n_points

    @property
    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    def _crops(self, points, centers, plane):
        return make_crops(points, centers, self.crop_radius, self.n_points, plane=plane,
                          support_band=self.config.support_band)

    def _autocast(self):
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _scoring_net(self) -> tuple[torch.nn.Module, torch.dtype]:
        """The network the shared scoring path runs: fp32, or a bf16 copy made once (autocast
        would re-cast every weight on every chunk). Encoding always runs in fp32 so that the cached
        features -- and the kNN graphs behind them -- keep float32 accuracy."""
        if self.precision != "bf16":
            return self.net, torch.float32
        if getattr(self, "_bf16_net", None) is None or self._bf16_src is not self.net:
            self._bf16_net = copy.deepcopy(self.net).to(torch.bfloat16).eval()
            self._bf16_src = self.net
        return self._bf16_net, torch.bfloat16

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(self.device)

    # -- encode -----------------------------------------------------------------------------------
    def encode(self, points, centers, plane=None) -> EncodedCrops:
        """Crop around every centre, resample, and run the encoder once per crop.

        points (N, 3) and centers (K, 3) in the world frame, metres; plane: the support plane
        ``[nx, ny, nz, d]``, which a model with ``config.support_band > 0`` leaves out of its crops
        (None: nothing is left out). Raises ValueError for NaN/inf, wrong shapes, or a centre with
        no points within r_c.
        """
        t0 = time.perf_counter()
        crops, ctr, n_raw = self._crops(points, centers, plane)
        feats: list[torch.Tensor] = []
        if self.config.shared_encoding:
            with torch.inference_mode():
                x = self._tensor(crops)
                per = _encode_chunk(self.config)
                chunks = [self.net.encode(x[i : i + per]) for i in range(0, len(x), per)]
                feats = [torch.cat([c[level] for c in chunks]).float() for level in range(len(chunks[0]))]
        return EncodedCrops(ctr, crops, n_raw, feats, self.name, time.perf_counter() - t0)

    # -- score ------------------------------------------------------------------------------------
    def _prepare(self, enc: EncodedCrops, rotations, translations, crop) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not isinstance(enc, EncodedCrops):
            raise ValueError(f"enc: expected EncodedCrops from encode(), got {type(enc).__name__}")
        if enc.config_name != self.name:
            raise ValueError(f"enc: encoded by model {enc.config_name!r}, not {self.name!r}")
        R = check_rotations(rotations, "rotations")
        t = check_translations(translations, "translations", count=len(R))
        return R, t, _crop_indices(crop, enc, t)

    def _run(self, enc: EncodedCrops, R: np.ndarray, t: np.ndarray, idx: np.ndarray, reencode: bool) -> np.ndarray:
        """Logits (M, 2) for validated inputs, in chunks that bound memory."""
        shared = self.config.shared_encoding and not reencode
        net, dt = self._scoring_net() if shared else (self.net, torch.float32)
        per = max(1, _SHARED_CHUNK_FLOATS // net.floats_per_grasp) if shared else _encode_chunk(self.config)
        Rt, tt = self._tensor(R).to(dt), self._tensor(t - enc.centers[idx]).to(dt)
        it = torch.from_numpy(idx).to(self.device)
        pts = None if shared else self._tensor(enc.points)
        features = [f.to(dt) for f in enc.features] if shared else []
        out = []
        with torch.inference_mode(), (contextlib.nullcontext() if shared else self._autocast()):
            for s in range(0, len(R), per):
                sl = slice(s, s + per)
                if shared:
                    cache = [f.index_select(0, it[sl]) for f in features]
                    out.append(net.forward_cached(cache, Rt[sl], tt[sl]).float())
                else:
                    out.append(net.forward_points(pts.index_select(0, it[sl]), Rt[sl], tt[sl]).float())
        return torch.cat(out).cpu().numpy()

    @staticmethod
    def _result(logits: np.ndarray) -> ScoreResult:
        q = 1.0 / (1.0 + np.exp(-logits[:, 0].astype(np.float64)))
        c = 1.0 / (1.0 + np.exp(-logits[:, 1].astype(np.float64)))
        return ScoreResult(q.astype(np.float32), c.astype(np.float32), (q * (1 - c)).astype(np.float32),
                           logits.astype(np.float32))

    def score(self, enc: EncodedCrops, rotations, translations, crop=None) -> ScoreResult:
        """Score grasps ``T_world_grasp = (R, t)`` against the cached crops.

        rotations (M, 3, 3), translations (M, 3) world frame; crop: None (nearest crop centre),
        an int, or (M,) indices. Shared-encoding models rotate the cached features (F R_j);
        the others re-encode every candidate's crop, as their architecture requires.
        """
        R, t, idx = self._prepare(enc, rotations, translations, crop)
        return self._result(self._run(enc, R, t, idx, reencode=False))

    def score_many(self, requests: list[tuple]) -> list[ScoreResult]:
        """Several ``(enc, rotations, translations, crop)`` requests in one fused pass (for
        micro-batching): the caches are concatenated so the network runs once."""
        if not requests:
            return []
        prepared = [self._prepare(*r) for r in requests]
        if len(requests) == 1:
            enc = requests[0][0]
            return [self._result(self._run(enc, *prepared[0], reencode=False))]
        encs = [r[0] for r in requests]
        offsets = np.cumsum([0] + [len(e) for e in encs])
        merged = EncodedCrops(
            np.concatenate([e.centers for e in encs]), np.concatenate([e.points for e in encs]),
            np.concatenate([e.n_raw for e in encs]),
            [torch.cat(fs) for fs in zip(*[e.features for e in encs])] if encs[0].features else [],
            self.name,
        )
        R = np.concatenate([p[0] for p in prepared])
        t = np.concatenate([p[1] for p in prepared])
        idx = np.concatenate([p[2] + off for p, off in zip(prepared, offsets)])
        logits = self._run(merged, R, t, idx, reencode=False)
        bounds = np.cumsum([0] + [len(p[0]) for p in prepared])
        return [self._result(logits[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]

    def score_reencode(self, points, centers, rotations, translations, crop=None, plane=None) -> ScoreResult:
        """The early-fusion computation with the same weights: crop, rotate each grasp's crop into
        its grasp frame (``R_j^T p_bar``) and run the encoder again for every grasp."""
        crops, ctr, n_raw = self._crops(points, centers, plane)
        enc = EncodedCrops(ctr, crops, n_raw, [], self.name)
        R, t, idx = self._prepare(enc, rotations, translations, crop)
        return self._result(self._run(enc, R, t, idx, reencode=True))
