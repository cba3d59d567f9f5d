"""Continuous grasp refinement with the Cross-Entropy Method (paper, "Grasp Planning Pipelines").

Search space: the 9-D pose x = [t, r1, r2] (translation and the first two columns of R),
standardised per crop by the seeds' mean and spread so that metres and unit vectors share one
scale; samples are projected back to SO(3) by Gram-Schmidt. Per crop: score the seeds, fit a
diagonal Gaussian to the top ``elite_frac``, then ``iterations`` x (sample ``samples``, score,
refit on the elites). All crops move in lock-step so that each round is ONE batched scoring call
(the encoded crops are shared, which is the whole point of encode-once-then-rotate).

:func:`cem_search` is generic over a scoring callable (tests drive it with an analytic objective);
:func:`plan_cem` binds it to a :class:`model.GraspEvaluator` with the paper's constraints
(approach angle <= 45 deg from -up, ||t - c_k|| <= r_c, violations get zero quality).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from model.pose import gram_schmidt
from planners.admissibility import REASONS, AdmissibilityParams, count_reasons, pose_masks
from planners.hand import FINGER_DEPTH, FINGER_WIDTH, MAX_OPENING
from planners.result import Grasp, PlanResult, grasps_from_arrays
from planners.seeds import SAMPLERS, Seeds, draw_seeds

__all__ = ["CEMParams", "CEMTrace", "cem_search", "plan_cem", "robust_scores", "admissible_seeds", "draw_admissible_seeds", "seed_masks", "estimate_widths"]

#: Floors of the per-dimension spread used to standardise (metres for t, unit-vector components
#: for r1, r2): when all seeds agree on a coordinate (e.g. exactly top-down r2 before noise) the
#: standardisation must not divide by ~0 and freeze that coordinate.
STD_FLOOR = np.array([2e-3] * 3 + [2e-2] * 6)
#: Floor of the sampling std in standardised units, so the elites never collapse to a point
#: before the last iteration (1 % of the seeds' spread).
MIN_STD = 1e-2

ScoreFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class CEMParams:
    """Paper defaults: 256 seeds + 10 x 128 samples = up to 1,536 evaluations per crop."""

    iterations: int = 10  # refinement rounds after scoring the seeds
    samples: int = 128  # candidates per crop per round
    elite_frac: float = 0.25  # top quarter refits the Gaussian
    seeds_per_crop: int = 256  # antipodal top-down seeds per crop
    seed_noise_deg: float = 15.0  # per-axis std of the seeds' local axis-angle perturbation
    #: early stop per crop (not in the paper; 0 = off, the paper's fixed budget): a crop stops
    #: after this many consecutive rounds in which its best score rose by no more than
    #: ``stop_min_gain``. The other crops' samples are unchanged (every crop's draw is made), so
    #: stopping only drops evaluations of crops that had stalled
    stop_patience: int = 0
    stop_min_gain: float = 0.0
    #: robust final pick (not in the paper; 0 = off): the best ``reselect_top`` admissible
    #: candidates of each crop are scored again at ``reselect_samples`` poses drawn with the label
    #: protocol's own pose noise (CONVENTIONS.md: translation sigma 2.5 mm, orientation 1 deg;
    #: a perturbed pose failing a scene test scores 0), and ranked by their mean score
    #: (:func:`robust_scores`): CEM maximises the network's score, so its best sample is where the
    #: network is most optimistic, and a spike one perturbation away from a collision is an error
    reselect_top: int = 0
    reselect_samples: int = 8
    reselect_sigma_m: float = 0.0025
    reselect_sigma_deg: float = 1.0

    def __post_init__(self) -> None:
        def is_int(v) -> bool:
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

        if not is_int(self.iterations) or self.iterations < 0:
            raise ValueError(f"iterations: expected an integer >= 0, got {self.iterations!r}")
        if not is_int(self.samples) or self.samples < 2:
            raise ValueError(f"samples: expected an integer >= 2 (a Gaussian needs 2 elites' worth), got {self.samples!r}")
        if not is_int(self.seeds_per_crop) or self.seeds_per_crop < 1:
            raise ValueError(f"seeds_per_crop: expected an integer >= 1, got {self.seeds_per_crop!r}")
        ef = self.elite_frac
        if isinstance(ef, bool) or not isinstance(ef, (int, float, np.floating)) or not (0 < ef <= 1):
            raise ValueError(f"elite_frac: expected a fraction in (0, 1], got {ef!r}")
        nd = self.seed_noise_deg
        if isinstance(nd, bool) or not isinstance(nd, (int, float, np.floating)) or not (np.isfinite(nd) and 0 <= nd <= 90):
            raise ValueError(f"seed_noise_deg: expected a standard deviation in [0, 90] degrees, got {nd!r}")
        if not is_int(self.stop_patience) or self.stop_patience < 0:
            raise ValueError(f"stop_patience: expected an integer >= 0 (0: no early stop), got {self.stop_patience!r}")
        g = self.stop_min_gain
        if isinstance(g, bool) or not isinstance(g, (int, float, np.floating)) or not (np.isfinite(g) and 0 <= g < 1):
            raise ValueError(f"stop_min_gain: expected a score gain in [0, 1), got {g!r}")
        if not is_int(self.reselect_top) or self.reselect_top < 0:
            raise ValueError(f"reselect_top: expected an integer >= 0 (0: no robust pick), got {self.reselect_top!r}")
        if not is_int(self.reselect_samples) or self.reselect_samples < 1:
            raise ValueError(f"reselect_samples: expected an integer >= 1, got {self.reselect_samples!r}")
        for name in ("reselect_sigma_m", "reselect_sigma_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a standard deviation >= 0, got {v!r}")

    def n_elites(self, population: int) -> int:
        return max(1, math.ceil(self.elite_frac * population))

    @property
    def max_evaluations_per_crop(self) -> int:
        return self.seeds_per_crop + self.iterations * self.samples

    def to_dict(self) -> dict:
        """The paper's five fields, plus the extensions (early stop, robust pick) that differ from
        their defaults: a manifest or log written before the extensions existed describes the same
        planner as one written with them off, so resumed folders and replayed logs still match."""
        d = asdict(self)
        for k in _EXTENSIONS:
            if d[k] == _EXTENSION_DEFAULTS[k]:
                del d[k]
        return d


#: CEMParams fields that are not the paper's, and their defaults (which switch them off)
_EXTENSIONS = ("stop_patience", "stop_min_gain", "reselect_top", "reselect_samples", "reselect_sigma_m",
               "reselect_sigma_deg")
_EXTENSION_DEFAULTS = {k: getattr(CEMParams(), k) for k in _EXTENSIONS}


@dataclass
class CEMTrace:
    """Every candidate cem_search evaluated, in evaluation order.

    rotations (E, 3, 3), translations (E, 3), group (E,) crop index, score (E,), round (E,)
    (-1 = seeds, i = CEM iteration i); mean (G, 9) the final Gaussian means in pose units;
    timings: "cem_seeds", "cem_iter_<i>", "cem" seconds.
    """

    rotations: np.ndarray
    translations: np.ndarray
    group: np.ndarray
    score: np.ndarray
    round: np.ndarray
    mean: np.ndarray
    timings: dict[str, float]


def _to9(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3, 3), (..., 3) -> (..., 9) = [t, R[:, 0], R[:, 1]]."""
    return np.concatenate([t, R[..., :, 0], R[..., :, 1]], axis=-1)


def _from9(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 9) -> (R (..., 3, 3) by Gram-Schmidt, t (..., 3))."""
    shape = x.shape[:-1]
    f = x.reshape(-1, 9)
    R = gram_schmidt(f[:, 3:6], f[:, 6:9])
    return R.reshape(*shape, 3, 3), f[:, :3].reshape(*shape, 3).copy()


def _elite_stats(z: np.ndarray, s: np.ndarray, n_el: int) -> tuple[np.ndarray, np.ndarray]:
    """z (G, N, 9) standardised candidates, s (G, N) scores -> mean, std (G, 9) of the top n_el.
    Stable sort so ties (e.g. a crop where everything scores 0) resolve the same way every run."""
    idx = np.argsort(-s, axis=1, kind="stable")[:, :n_el]
    el = np.take_along_axis(z, idx[:, :, None], axis=1)
    return el.mean(1), np.maximum(el.std(1), MIN_STD)


def cem_search(
    score_fn: ScoreFn,
    seed_rotations: np.ndarray,
    seed_translations: np.ndarray,
    *,
    params: CEMParams = CEMParams(),
    rng: np.random.Generator | None = None,
) -> CEMTrace:
    """CEM over G independent groups (crops) at once.

    score_fn(R (B, 3, 3), t (B, 3), group (B,) int) -> (B,) scores, higher is better; called once
    for the seeds and once per iteration with the groups still running concatenated (group-major
    order; all of them unless ``params.stop_patience`` stopped some, see :class:`CEMParams`).
    seed_rotations (G, S, 3, 3), seed_translations (G, S, 3): the starting population per group
    (``params.seeds_per_crop`` is not used here: S is whatever is passed).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    R0 = np.asarray(seed_rotations, dtype=np.float64)
    t0 = np.asarray(seed_translations, dtype=np.float64)
    if R0.ndim != 4 or R0.shape[2:] != (3, 3):
        raise ValueError(f"seed_rotations: expected shape (G, S, 3, 3), got {R0.shape}")
    if t0.shape != R0.shape[:2] + (3,):
        raise ValueError(f"seed_translations: expected shape {R0.shape[:2] + (3,)}, got {t0.shape}")
    G, S = R0.shape[:2]
    if S < 1:
        raise ValueError("seed_rotations: expected at least one seed per group, got 0")
    timings: dict[str, float] = {}
    Rs, ts, gs, ss, rs = [], [], [], [], []

    def evaluate(R: np.ndarray, t: np.ndarray, rnd: int, groups: np.ndarray) -> np.ndarray:
        g = np.repeat(groups, R.shape[1])
        s = np.asarray(score_fn(R.reshape(-1, 3, 3), t.reshape(-1, 3), g), dtype=np.float64)
        if s.shape != (len(g),):
            raise ValueError(f"score_fn: returned shape {s.shape}, expected ({len(g)},)")
        if not np.all(np.isfinite(s)):
            raise ValueError("score_fn: returned NaN or inf")
        Rs.append(R.reshape(-1, 3, 3)), ts.append(t.reshape(-1, 3)), gs.append(g), ss.append(s)
        rs.append(np.full(len(g), rnd))
        return s.reshape(len(groups), -1)

    t_cem = time.perf_counter()
    x0 = _to9(R0, t0)  # (G, S, 9)
    mu = x0.mean(1, keepdims=True)
    sd = np.maximum(x0.std(1, keepdims=True), STD_FLOOR)
    s0 = evaluate(R0, t0, -1, np.arange(G))
    m, s = _elite_stats((x0 - mu) / sd, s0, params.n_elites(S))
    timings["cem_seeds"] = time.perf_counter() - t_cem
    best, stale = s0.max(1), np.zeros(G, dtype=np.int64)
    active = np.ones(G, dtype=bool)
    for it in range(params.iterations):
        if not active.any():
            break
        t_it = time.perf_counter()
        z = m[:, None, :] + s[:, None, :] * rng.standard_normal((G, params.samples, 9))
        R, t = _from9(z * sd + mu)
        act = np.flatnonzero(active)
        sc = evaluate(R[act], t[act], it, act)
        # Refit on the projected (valid) poses, not on the raw samples, so the Gaussian tracks
        # what was actually scored.
        m[act], s[act] = _elite_stats((_to9(R[act], t[act]) - mu[act]) / sd[act], sc, params.n_elites(params.samples))
        if params.stop_patience:
            top = sc.max(1)
            stale[act] = np.where(top > best[act] + params.stop_min_gain, 0, stale[act] + 1)
            best[act] = np.maximum(best[act], top)
            active &= stale < params.stop_patience
        timings[f"cem_iter_{it}"] = time.perf_counter() - t_it
    timings["cem"] = time.perf_counter() - t_cem
    return CEMTrace(
        np.concatenate(Rs), np.concatenate(ts), np.concatenate(gs), np.concatenate(ss), np.concatenate(rs),
        m * sd[:, 0] + mu[:, 0], timings,
    )


def estimate_widths(R: np.ndarray, t: np.ndarray, crop_points, crop: np.ndarray) -> np.ndarray:
    """Opening (m) needed to close on the points between the fingers, NaN where none.

    R (M,3,3), t (M,3), crop_points: per crop index a (P, 3) world-frame array (the crop's points,
    or the whole observed scene for every crop), crop (M,). The closing region is
    ``planners.hand.closing_region`` plus 5 mm beyond the fingertips for points they touch.
    """
    out = np.full(len(R), np.nan)
    hx, hy = MAX_OPENING / 2, FINGER_WIDTH / 2
    for i in range(len(R)):
        pg = (np.asarray(crop_points[crop[i]], np.float64) - t[i]) @ R[i]  # (P, 3) in the grasp frame: R^T (p - t)
        inside = (np.abs(pg[:, 0]) <= hx) & (np.abs(pg[:, 1]) <= hy) & (pg[:, 2] >= -FINGER_DEPTH) & (pg[:, 2] <= 0.005)
        if inside.any():
            xs = pg[inside, 0]
            out[i] = float(xs.max() - xs.min())
    return out


def _check_common(up, max_approach_deg, top_k, allow_none_top_k: bool) -> np.ndarray:
    u = np.asarray(up, dtype=np.float64)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
        raise ValueError(f"up: expected a finite non-zero 3-vector, got {np.asarray(up).tolist()}")
    a = max_approach_deg
    if isinstance(a, bool) or not isinstance(a, (int, float, np.floating)) or not (np.isfinite(a) and 0 <= a <= 180):
        raise ValueError(f"max_approach_deg: expected degrees in [0, 180], got {a!r}")
    if top_k is None and allow_none_top_k:
        return u / np.linalg.norm(u)
    if isinstance(top_k, bool) or not isinstance(top_k, (int, np.integer)) or top_k < 1:
        raise ValueError(f"top_k: expected an integer >= 1{' or None' if allow_none_top_k else ''}, got {top_k!r}")
    return u / np.linalg.norm(u)


def _check_seed(seed) -> None:
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
        raise ValueError(f"seed: expected an integer or None, got {seed!r}")


def top_per_crop(order_score: np.ndarray, crop: np.ndarray, K: int, top_k: int | None) -> list[np.ndarray]:
    """Indices of the best ``top_k`` candidates of each crop (best first; stable on ties)."""
    out = []
    for k in range(K):
        idx = np.flatnonzero(crop == k)
        idx = idx[np.argsort(-order_score[idx], kind="stable")]
        out.append(idx if top_k is None else idx[:top_k])
    return out


#: Seeds drawn per kept seed when scene tests are on: the admissible ones are kept first, so CEM
#: starts from poses the robot can execute.
SEED_OVERSAMPLE = 4


def seed_masks(seeds: Seeds, n: int, masks_of) -> dict[str, np.ndarray]:
    """The tests of (K, S) seeds, flattened crop-major, run in draw order n columns at a time and
    only for crops that still lack n admissible seeds: :func:`admissible_seeds` keeps the first n
    admissible ones, so seeds after them are never kept and need no test (their "ok" is False,
    their reasons all False). masks_of(R, t, crop) -> {reason: (B,) bool, "ok": (B,) bool}."""
    K, S = seeds.rotations.shape[:2]
    out: dict[str, np.ndarray] | None = None
    for c0 in range(0, S, n):
        ok = np.zeros((K, S), bool) if out is None else out["ok"].reshape(K, S)
        need = np.flatnonzero(ok.sum(1) < n)
        if need.size == 0:
            break
        cols = np.arange(c0, min(S, c0 + n))
        flat = (need[:, None] * S + cols[None, :]).reshape(-1)
        m = masks_of(seeds.rotations.reshape(-1, 3, 3)[flat], seeds.translations.reshape(-1, 3)[flat],
                     np.repeat(need, len(cols)))
        if out is None:
            out = {r: np.zeros(K * S, bool) for r in m}
        for r, v in m.items():
            out[r][flat] = v
    return out


def admissible_seeds(seeds: Seeds, n: int, ok: np.ndarray) -> tuple[Seeds, np.ndarray, np.ndarray]:
    """Keep ``n`` seeds per crop, admissible ones first (in draw order, which is random), the
    rest filled with inadmissible ones so that every crop keeps ``n``. ok: (K, S) bool.
    Returns the kept seeds, (K,) how many of them are admissible, and (K, n) the kept columns."""
    K = seeds.rotations.shape[0]
    idx = np.argsort(~ok, axis=1, kind="stable")[:, :n]
    take = lambda a: np.take_along_axis(a, idx.reshape(K, n, *([1] * (a.ndim - 2))), axis=1)
    kept = Seeds(take(seeds.rotations), take(seeds.translations), take(seeds.widths), seeds.antipodal_pairs,
                 seeds.reason)
    return kept, np.minimum(ok.sum(1), n), idx


def draw_admissible_seeds(sampler: str, n: int, masks_of, *, scene_tests: bool, **draw) -> tuple[Seeds, np.ndarray, dict]:
    """``n`` seeds per crop from ``sampler`` (``draw``: the other arguments of ``draw_seeds``),
    drawn ``SEED_OVERSAMPLE`` times over when scene tests are on, admissible ones kept first.
    Returns the kept (K, n) seeds, (K,) how many are admissible, and their tests (crop-major
    flattened masks, as ``masks_of`` gives them) so that the planner does not run them again."""
    seeds = draw_seeds(sampler, n=n * (SEED_OVERSAMPLE if scene_tests else 1), **draw)
    K, S = seeds.rotations.shape[:2]
    sm = seed_masks(seeds, n, masks_of)
    seeds, n_adm, kept = admissible_seeds(seeds, n, sm["ok"].reshape(K, S))
    flat_kept = (kept + S * np.arange(K)[:, None]).reshape(-1)
    return seeds, n_adm, {r: v[flat_kept] for r, v in sm.items()}


def robust_scores(score_poses: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray], R: np.ndarray,
                  t: np.ndarray, group: np.ndarray, score: np.ndarray, params: CEMParams,
                  rng: np.random.Generator) -> np.ndarray:
    """Mean score of each candidate over itself and ``params.reselect_samples`` perturbed copies:
    ``s_bar_j = (s_j + sum_p s(R_j exp([w_p]x), t_j + e_p)) / (P + 1)``, w_p ~ N(0, sigma_r^2 I)
    in the grasp's own frame, e_p ~ N(0, sigma_t^2 I). score_poses(R, t, group) scores poses
    (0 where a scene test fails). R (M, 3, 3), t (M, 3), group (M,), score (M,) -> (M,)."""
    from planners.seeds import perturb_rotations

    P = params.reselect_samples
    Rp = perturb_rotations(np.repeat(R, P, axis=0), np.deg2rad(params.reselect_sigma_deg), rng)
    tp = np.repeat(t, P, axis=0) + rng.normal(scale=params.reselect_sigma_m, size=(len(t) * P, 3))
    sp = np.asarray(score_poses(Rp, tp, np.repeat(group, P)), dtype=np.float64).reshape(len(t), P)
    return (np.asarray(score, dtype=np.float64) + sp.sum(1)) / (P + 1)


def plan_cem(
    ev,
    enc,
    *,
    scene=None,
    up=(0.0, 0.0, 1.0),
    params: CEMParams = CEMParams(),
    max_approach_deg: float = 45.0,
    top_k: int = 5,
    seed: int | None = 0,
    admissibility: AdmissibilityParams = AdmissibilityParams(),
    sampler: str = SAMPLERS[0],
    instances: np.ndarray | None = None,
    should_stop=None,
) -> PlanResult:
    """Refine grasps on every encoded crop with CEM, scored by ``ev``.

    ev: a ``model.GraspEvaluator``; enc: its ``EncodedCrops`` (K crops, world frame centres).
    scene: the observation (``planners.scene.ObservedScene``) for the seed sampler and the scene
    tests (``planners.admissibility``); None: seeds from the crop points, only the paper's tests.
    Candidates failing a test get quality 0 (and are never returned); ``PlanResult.dropped``
    counts them by first failing test. One ``np.random.default_rng(seed)`` drives seeds and CEM:
    same inputs + seed -> same plan. instances: (K,) instance label per crop (-1: unknown).
    should_stop: None or a callable that raises to abandon the plan (a service's client went away
    or its time budget ran out); called before every batch of pose tests and every CEM round, so a
    plan stops within one round. It never changes a plan that it lets finish.
    Timings: "sample", "cem_seeds", "cem_iter_<i>", "cem", "select", "total" (seconds), and
    "admissibility": the share of them spent in the pose tests.
    """
    t_start = time.perf_counter()
    if not isinstance(params, CEMParams):
        raise ValueError(f"params: expected CEMParams, got {type(params).__name__}")
    if not isinstance(admissibility, AdmissibilityParams):
        raise ValueError(f"admissibility: expected AdmissibilityParams, got {type(admissibility).__name__}")
    u = _check_common(up, max_approach_deg, top_k, allow_none_top_k=False)
    _check_seed(seed)
    K = len(enc)
    if K == 0:
        return PlanResult(reason="no crops to plan on (0 crop centres)", per_crop=[],
                          timings={"total": time.perf_counter() - t_start})
    rng = np.random.default_rng(seed)
    centers = np.asarray(enc.centers, dtype=np.float64)
    crop_points = np.asarray(enc.points, dtype=np.float64) + centers[:, None, :]  # (K, P, 3) world
    r_c = float(ev.crop_radius)

    t_tests = [0.0]

    def masks_of(R, t, g):
        if should_stop is not None:
            should_stop()
        t1 = time.perf_counter()
        m = pose_masks(R, t, g, centers, up=u, max_approach_deg=max_approach_deg, crop_radius=r_c, scene=scene,
                       params=admissibility)
        t_tests[0] += time.perf_counter() - t1
        return m

    t0 = time.perf_counter()
    n_seed = params.seeds_per_crop
    scene_tests = admissibility.applies(scene)
    seeds, n_adm_seeds, seed_tests = draw_admissible_seeds(
        sampler, n_seed, masks_of, scene_tests=scene_tests, crop_points=crop_points, centers=centers, scene=scene,
        crop_radius=r_c, instances=instances, up=u, noise_deg=params.seed_noise_deg, rng=rng,
        clearance=admissibility.clearance)
    pending = [seed_tests]  # CEM's first round is the seeds: their tests are done
    t_sample = time.perf_counter() - t0

    qs, cs, oks, n_eval = [], [], [], [0]
    dropped = {r: 0 for r in REASONS}
    timings_extra: dict[str, float] = {}

    def score_admissible(R: np.ndarray, t: np.ndarray, g: np.ndarray, ok: np.ndarray):
        """(q, c, score) of the poses, the network run on the admissible ones only (0 elsewhere)."""
        q = np.zeros(len(R), dtype=np.float32)
        c = np.zeros(len(R), dtype=np.float32)
        sc = np.zeros(len(R), dtype=np.float32)
        if ok.any():
            out = ev.score(enc, R[ok].astype(np.float32), t[ok].astype(np.float32), crop=g[ok])
            q[ok], c[ok], sc[ok] = out.quality, out.collision, out.score
            n_eval[0] += int(ok.sum())
        return q, c, sc

    def score_fn(R: np.ndarray, t: np.ndarray, g: np.ndarray) -> np.ndarray:
        if should_stop is not None:
            should_stop()
        m = pending.pop() if pending else masks_of(R, t, g)
        for r, v in count_reasons(m).items():
            dropped[r] += v
        q, c, sc = score_admissible(R, t, g, m["ok"])
        qs.append(q), cs.append(c), oks.append(m["ok"])
        return sc

    try:
        trace = cem_search(score_fn, seeds.rotations, seeds.translations, params=params, rng=rng)
    finally:
        if scene is not None:
            scene.release()

    t0 = time.perf_counter()
    q_all, c_all, ok = np.concatenate(qs), np.concatenate(cs), np.concatenate(oks)
    s_all = trace.score
    # Inadmissible candidates rank below every admissible one, even one scoring exactly 0.
    rank = np.where(ok, s_all, -1.0)
    if params.reselect_top:
        # the re-scored candidates (robust score in [0, 1], shifted above every raw score) first
        top = np.concatenate(top_per_crop(rank, trace.group, K, params.reselect_top))
        top = top[ok[top]]
        if len(top):
            t1 = time.perf_counter()
            rob = robust_scores(lambda R, t, g: score_admissible(R, t, g, masks_of(R, t, g)["ok"])[2],
                                trace.rotations[top], trace.translations[top], trace.group[top], s_all[top],
                                params, rng)
            rank[top] = 1.0 + rob
            timings_extra = {"reselect": time.perf_counter() - t1}
    picks = top_per_crop(rank, trace.group, K, top_k)
    picks = [p[ok[p]] for p in picks]
    flat = np.concatenate(picks) if picks else np.zeros(0, dtype=np.int64)
    width_pts = [scene.points] * K if scene is not None else crop_points
    widths = estimate_widths(trace.rotations[flat], trace.translations[flat], width_pts, trace.group[flat])
    all_grasps = grasps_from_arrays(trace.rotations[flat], trace.translations[flat], q_all[flat], c_all[flat],
                                    s_all[flat], trace.group[flat], widths)
    per_crop: list[list[Grasp]] = []
    pos = 0
    for p in picks:
        per_crop.append(all_grasps[pos:pos + len(p)])
        pos += len(p)
    # by rank: the raw score, or the robust one for re-scored candidates; stable: crop order on ties
    overall = [all_grasps[i] for i in np.argsort(-rank[flat], kind="stable")[:top_k]]

    reasons = [r for r in [seeds.reason] if r]
    empty = [k for k, gk in enumerate(per_crop) if not gk]
    if empty:
        reasons.append(f"no admissible grasp found in crop(s) {empty}")
    timings = {"sample": t_sample, **trace.timings, **timings_extra, "select": time.perf_counter() - t0,
               "admissibility": t_tests[0], "total": time.perf_counter() - t_start}
    info = {"sampler": sampler, "antipodal_pairs": [int(v) for v in seeds.antipodal_pairs],
            "admissible_seeds": [int(v) for v in n_adm_seeds], "admissibility": admissibility.to_dict() if
            scene_tests else None, "plane_source": None if scene is None else scene.plane_source}
    return PlanResult(overall, per_crop, n_eval[0], len(s_all), timings, "; ".join(reasons) or None,
                      {k: v for k, v in dropped.items() if v}, info)
