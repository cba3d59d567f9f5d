"""On-policy hard examples: the grasps a given network itself picks, labelled by the dataset's physics.

The generator's samplers (``sim.grasps``) never propose the poses the planner ends up executing with
a trained network, and those are where its false positives live: in clutter a v2 EquiGQNet scored
picks q 0.52-0.78 that the dataset's own labels call failures. Per training scene:

1. the scene is generated, built and rendered exactly as ``sim.dataset.generate_shard`` does it
   (same ``generate_scene``, object set, split ids, camera) and observed as the planner sees it
   (``sim.grasps.observe``: labels = instances, the table plane z = 0 given);
2. one crop per object instance with at least ``MIN_CLUSTER_POINTS`` visible points, centred at the
   centroid of those points (``planners.crops.find_crop_centers`` with labels: the service's label
   crops), all crops encoded once (``GraspEvaluator.encode``);
3. ``planners.cem.plan_cem`` on them with the default planner (image antipodal seeds, every scene
   admissibility test, 45 deg approach limit; CEM budget ``CEMParams``, the paper's by default),
   the scene seed as the planner's seed; of each crop's admissible candidates (every one CEM
   scored, or the best ``pool``) the ``picks_per_object`` best *distinct* ones are kept (greedily
   by q (1 - c): a candidate within ``distinct_m`` and ``distinct_deg`` of a kept one is the same
   grasp; a parallel jaw turned 180 deg about its approach axis is too). CEM converges: on the
   smoke scenes (data/README.md) the best 128 candidates of most crops were all one grasp, so by
   default the picks come from all of them;
4. every pick is labelled with ``sim.trial.label_grasp`` as the generator labels its candidates:
   same protocol (``n_trials``, ``early_stop``, ``label``), the crop's instance as the target,
   perturbations drawn from ``np.random.default_rng(scene seed)``.

Shards are the dataset format (``sim.dataset``), sampler ``Sampler.PLANNER_PICK`` and the two
extra columns ``net_q`` / ``net_c`` (the network's own q and c of the pick), one scene per shard,
resumable through ``sim.dataset.resume_folder`` / ``run_shards`` like ``equigq data generate``.

Scene seeds: ``scene_seed(seed, "onpolicy/<split>", i)`` by default, a seed space the generator
never uses (its keys are ``"<seed>/<split>/<i>"`` with a split name), so the picks come from
scenes the network was not trained on; ``scene_seeds="generate"`` takes the generator's own scenes
(scene i of ``equigq data generate --seed S --split X``) instead.
"""
from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from planners.admissibility import AdmissibilityParams
from planners.cem import CEMParams
from planners.crops import MIN_CLUSTER_POINTS
from planners.seeds import SAMPLERS

__all__ = ["OnPolicyConfig", "Pick", "ScenePicks", "planner_picks", "distinct_picks", "onpolicy_shard",
           "generate_onpolicy", "onpolicy_scene_seed", "pick_code_version", "PICK_CODE", "SCENE_SEEDS", "MIX_RECORD"]

#: where scene i's seed comes from: our own seed space, or the generator's (its scene i)
SCENE_SEEDS = ("onpolicy", "generate")
#: the manifest's and shards' ``mix``: every grasp is a planner pick
MIX_RECORD = {"name": "onpolicy", "shares": {"planner_pick": 1.0}}
#: the files that decide which grasp is picked, on top of those that decide a label
#: (``sim.dataset.LABEL_CODE``): this module, the crop centres, the network and its crops.
PICK_CODE = ("sim/onpolicy.py", "planners/crops.py", "planners/result.py", "model/crop.py", "model/evaluator.py",
             "model/config.py", "model/network.py", "model/encoder.py", "model/fusion.py", "model/graph.py",
             "model/layers.py", "model/pose.py")


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and np.isfinite(v)


@dataclass(frozen=True)
class OnPolicyConfig:
    """What an on-policy folder is made of. ``weights``: the proposer's checkpoint file (where it is
    read, not part of the folder's identity); ``weights_id``: its ``GraspEvaluator.weights_id``
    (part of it: other weights are another folder)."""

    weights: str
    weights_id: str
    split: str = "train"
    n_scenes: int = 10
    seed: int = 0
    object_set: str = "mixed"
    n_objects: tuple[int, int] = (1, 12)
    n_trials: int = 25
    early_stop: int = 5
    label: str = "fast"
    picks_per_object: int = 4
    scene_seeds: str = "onpolicy"
    cem: CEMParams = field(default_factory=CEMParams)
    max_approach_deg: float = 45.0
    sampler: str = SAMPLERS[0]
    pool: int | None = None  # best admissible candidates per crop the picks come from (None: all)
    distinct_m: float = 0.005
    distinct_deg: float = 10.0
    precision: str = "fp32"

    def __post_init__(self):
        # the scene and label settings mean what they mean for the generator: its checks raise
        self.generation
        if not isinstance(self.weights_id, str) or not self.weights_id or self.weights_id.startswith("random-init"):
            raise ValueError(f"weights_id: expected the id of trained weights, got {self.weights_id!r}")
        if not _is_int(self.picks_per_object) or self.picks_per_object < 1:
            raise ValueError(f"picks_per_object: expected an integer >= 1, got {self.picks_per_object!r}")
        if self.pool is not None and (not _is_int(self.pool) or self.pool < self.picks_per_object):
            raise ValueError(f"pool: expected None (all) or an integer >= picks_per_object "
                             f"({self.picks_per_object}), got {self.pool!r}")
        if self.scene_seeds not in SCENE_SEEDS:
            raise ValueError(f"scene_seeds: expected one of {SCENE_SEEDS}, got {self.scene_seeds!r}")
        if not isinstance(self.cem, CEMParams):
            raise ValueError(f"cem: expected CEMParams, got {type(self.cem).__name__}")
        if not _is_num(self.max_approach_deg) or not 0 <= self.max_approach_deg <= 180:
            raise ValueError(f"max_approach_deg: expected degrees in [0, 180], got {self.max_approach_deg!r}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler: expected one of {list(SAMPLERS)}, got {self.sampler!r}")
        if not _is_num(self.distinct_m) or self.distinct_m < 0:
            raise ValueError(f"distinct_m: expected metres >= 0, got {self.distinct_m!r}")
        if not _is_num(self.distinct_deg) or not 0 <= self.distinct_deg <= 180:
            raise ValueError(f"distinct_deg: expected degrees in [0, 180], got {self.distinct_deg!r}")
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision: expected 'fp32' or 'bf16', got {self.precision!r}")

    @property
    def generation(self):
        """The generator's config of the same scenes and labels (one scene per shard)."""
        from sim.dataset import GenerationConfig

        return GenerationConfig(split=self.split, n_scenes=self.n_scenes, scenes_per_shard=1, seed=self.seed,
                                object_set=self.object_set, n_objects=tuple(self.n_objects), n_trials=self.n_trials,
                                early_stop=self.early_stop, label=self.label)

    def identity(self) -> dict:
        """What must match for a resumed run to extend a folder (n_scenes may grow; the weights may
        move, their id may not)."""
        d = asdict(self)
        for k in ("n_scenes", "weights"):
            d.pop(k)
        d["n_objects"] = list(d["n_objects"])
        d["cem"] = self.cem.to_dict()
        d["admissibility"] = AdmissibilityParams().to_dict()  # the planner's defaults: recorded, not settable
        d["kind"] = "onpolicy"
        d["scenes_per_shard"] = 1
        return d

    def planner(self) -> dict:
        """The planner's parameters as the manifest records them."""
        return {"method": "cem", "cem": self.cem.to_dict(), "max_approach_deg": self.max_approach_deg,
                "sampler": self.sampler, "admissibility": AdmissibilityParams().to_dict(), "pool": self.pool,
                "picks_per_object": self.picks_per_object, "distinct_m": self.distinct_m,
                "distinct_deg": self.distinct_deg, "min_points": MIN_CLUSTER_POINTS, "precision": self.precision,
                "seed": "scene seed"}


def onpolicy_scene_seed(cfg: OnPolicyConfig, index: int) -> int:
    from sim.dataset import scene_seed

    return scene_seed(cfg.seed, cfg.split if cfg.scene_seeds == "generate" else f"onpolicy/{cfg.split}", index)


@functools.lru_cache(maxsize=1)
def pick_code_version() -> dict:
    """``sim.dataset.code_version()`` (the label code's hash, comparable with the generator's shards)
    plus ``pick_code_sha256`` over ``LABEL_CODE`` and ``PICK_CODE``: the code that chose the grasps."""
    from sim.dataset import LABEL_CODE, code_version, files_sha256

    return {**code_version(), "pick_code_sha256": files_sha256(LABEL_CODE + PICK_CODE)}


# -- picking ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pick:
    """One kept planner pick: ``T_world_grasp`` (R, t), the crop's instance, the network's scores."""

    R: np.ndarray
    t: np.ndarray
    instance: int
    net_q: float
    net_c: float
    score: float
    rank: int  # 0 = the object's best pick


@dataclass
class ScenePicks:
    picks: list[Pick]
    per_object: list[dict]  # instance, visible points, admissible candidates seen, picks kept
    timings: dict[str, float]  # encode, plan (seconds)
    evaluations: int
    reason: str | None


def _rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """(3,3), (M,3,3) -> (M,) angles (rad) between Ra and each Rb."""
    c = (np.einsum("ij,mij->m", Ra, Rb) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


#: a parallel jaw turned half a turn about its approach axis (z) is the same grasp: x, y -> -x, -y
_FLIP = np.diag([-1.0, -1.0, 1.0])


def distinct_picks(R: np.ndarray, t: np.ndarray, k: int, distinct_m: float = 0.005,
                   distinct_deg: float = 10.0) -> list[int]:
    """Indices of at most ``k`` grasps, taken in the given (best-first) order, skipping every grasp
    within ``distinct_m`` of a kept one's TCP *and* within ``distinct_deg`` of its rotation (or of
    that rotation turned 180 deg about the approach axis). R (M,3,3), t (M,3)."""
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    if len(R) != len(t):
        raise ValueError(f"t: expected {len(R)} translations (one per rotation), got {len(t)}")
    if not _is_int(k) or k < 0:
        raise ValueError(f"k: expected an integer >= 0, got {k!r}")
    lim = np.deg2rad(distinct_deg)
    kept: list[int] = []
    for i in range(len(R)):
        if len(kept) >= k:
            break
        if kept:
            near = np.linalg.norm(t[kept] - t[i], axis=1) <= distinct_m
            if near.any():
                Rk = R[kept][near]
                ang = np.minimum(_rotation_angle(R[i], Rk), _rotation_angle(R[i] @ _FLIP, Rk))
                if np.any(ang <= lim):
                    continue
        kept.append(i)
    return kept


def planner_picks(ev, points: np.ndarray, labels: np.ndarray, observed, *, k: int, params: CEMParams = CEMParams(),
                  pool: int | None = None, seed: int = 0, max_approach_deg: float = 45.0, sampler: str = SAMPLERS[0],
                  distinct_m: float = 0.005, distinct_deg: float = 10.0) -> ScenePicks:
    """The ``k`` best distinct planner picks of every object of one observation.

    ev: a ``GraspEvaluator``; points (N,3) / labels (N,) the rendered cloud (labels = instance, -1
    table); observed: its ``ObservedScene`` (``sim.grasps.observe``). Crops as the service's label
    crops; ``plan_cem`` with its default admissibility on all crops at once (as the cell plans: one
    request for the whole scene), ``top_k=pool`` candidates per crop (None: every candidate), then
    ``distinct_picks``."""
    from planners.cem import plan_cem
    from planners.crops import find_crop_centers

    if not _is_int(k) or k < 1:
        raise ValueError(f"k: expected an integer >= 1, got {k!r}")
    if pool is not None and (not _is_int(pool) or pool < k):
        raise ValueError(f"pool: expected None (all) or an integer >= k ({k}), got {pool!r}")
    labels = np.asarray(labels)
    n_inst = len(np.unique(labels[labels >= 0]))
    timings = {"encode": 0.0, "plan": 0.0}
    if n_inst == 0:
        return ScenePicks([], [], timings, 0, "no object visible")
    cc = find_crop_centers(points, labels=labels, crop_radius=ev.crop_radius, max_crops=n_inst)
    if len(cc) == 0:
        return ScenePicks([], [], timings, 0, cc.reason)
    t0 = time.perf_counter()
    enc = ev.encode(np.asarray(points, np.float32), cc.centers, plane=observed.plane)
    timings["encode"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = plan_cem(ev, enc, scene=observed, instances=cc.instances, params=params,
                   top_k=params.max_evaluations_per_crop if pool is None else pool, seed=seed,
                   max_approach_deg=max_approach_deg, sampler=sampler)
    timings["plan"] = time.perf_counter() - t0
    picks, per_object = [], []
    for c, grasps in enumerate(res.per_crop):
        inst = int(cc.instances[c])
        R = np.array([g.matrix[:3, :3] for g in grasps]).reshape(-1, 3, 3)
        t = np.array([g.matrix[:3, 3] for g in grasps]).reshape(-1, 3)
        keep = distinct_picks(R, t, k, distinct_m, distinct_deg)
        for rank, i in enumerate(keep):
            g = grasps[i]
            picks.append(Pick(R[i], t[i], inst, float(g.quality), float(g.collision), float(g.score), rank))
        per_object.append({"instance": inst, "visible_points": int(cc.sizes[c]), "candidates": len(grasps),
                           "picks": len(keep), "best_q": float(grasps[0].quality) if grasps else None})
    return ScenePicks(picks, per_object, timings, int(res.evaluations), res.reason)


# -- one shard ----------------------------------------------------------------------------------------
_EVALUATORS: dict = {}


def _evaluator(cfg: OnPolicyConfig):
    """The proposer, loaded once per process; refuses a file that is no longer the folder's weights."""
    from model.evaluator import GraspEvaluator

    key = (str(cfg.weights), cfg.precision)
    ev = _EVALUATORS.get(key)
    if ev is None:
        ev = GraspEvaluator.load(cfg.weights, device="cpu", precision=cfg.precision)
        _EVALUATORS.clear()
        _EVALUATORS[key] = ev
    if ev.weights_id != cfg.weights_id:
        raise ValueError(f"weights: {cfg.weights} has id {ev.weights_id}, the folder's proposer is {cfg.weights_id}")
    return ev


def onpolicy_shard(cfg: OnPolicyConfig, shard: int, out: str, camera: dict | None = None, threads: int = 1) -> dict:
    """Plan on and label scene ``shard`` (one scene per shard), write ``shard_{shard:05d}.npz``;
    returns the manifest entry. ``threads``: torch intra-op threads while it runs."""
    import torch

    from model.pose import Pose
    from sim.dataset import _ARRAYS, FORMAT, _sensor, write_shard
    from sim.grasps import Sampler, observe
    from sim.gripper import Gripper
    from sim.objects import load_object_set
    from sim.scene import build_scene, generate_scene
    from sim.trial import PROTOCOLS, label_grasp
    from sim.world import World

    t0, cpu0 = time.time(), time.process_time()
    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        ev = _evaluator(cfg)
        protocol = PROTOCOLS[cfg.label]
        sensor = _sensor(camera)
        oset = load_object_set(cfg.object_set)
        ids = oset.usable_ids(cfg.split)
        cols: dict[str, list] = {k: [] for k in _ARRAYS}
        net_q, net_c = [], []
        world = World()
        try:
            seed = onpolicy_scene_seed(cfg, shard)
            spec = generate_scene(seed, ids, tuple(cfg.n_objects), cfg.object_set, world=world, sensor=sensor)
            scene = build_scene(spec, world, oset)
            cloud = scene.render()  # before the hand is loaded, as the generator renders
            observed = observe(cloud)
            gripper = Gripper(world)
            sp = planner_picks(ev, cloud.points, cloud.labels, observed, k=cfg.picks_per_object, params=cfg.cem,
                               pool=cfg.pool, seed=seed, max_approach_deg=cfg.max_approach_deg, sampler=cfg.sampler,
                               distinct_m=cfg.distinct_m, distinct_deg=cfg.distinct_deg)
            t_label = time.perf_counter()
            rng = np.random.default_rng(seed)
            state = world.save_state()
            for p in sp.picks:
                pose = Pose(p.R, p.t)
                lab = label_grasp(scene, gripper, pose, p.instance, rng, state, cfg.n_trials, cfg.early_stop,
                                  protocol=protocol)
                cols["scene"].append(shard)
                cols["instance"].append(p.instance)
                cols["position"].append(pose.t)
                cols["quaternion"].append(pose.quaternion)
                cols["successes"].append(lab.successes)
                cols["trials"].append(lab.trials)
                cols["collision"].append(lab.collision)
                cols["sampler"].append(int(Sampler.PLANNER_PICK))
                net_q.append(p.net_q)
                net_c.append(p.net_c)
            world.p.removeState(state)
            label_s = time.perf_counter() - t_label
        finally:
            world.close()
    finally:
        torch.set_num_threads(threads_before)
    arrays = {k: np.asarray(v, dtype=dt).reshape((-1, 3) if k == "position" else (-1, 4) if k == "quaternion"
                                                 else (-1,)) for k, (v, dt) in
              ((k, (cols[k], _ARRAYS[k])) for k in _ARRAYS)}
    meta = {"format": FORMAT, "shard": shard, "first_scene": shard, "n_scenes": 1, "config": cfg.identity(),
            "mix": MIX_RECORD, "code": pick_code_version(), "camera": sensor.sensor_dict(),
            "protocol": {**asdict(protocol), "checkpoints": [list(c) for c in protocol.checkpoints]},
            "proposer": _proposer(cfg, ev), "planner": cfg.planner(), "scene_seed": int(seed),
            "picks": len(sp.picks), "per_object": sp.per_object, "evaluations": sp.evaluations, "reason": sp.reason,
            "timings": {**{k: round(v, 3) for k, v in sp.timings.items()}, "label": round(label_s, 3)},
            "seconds": time.time() - t0, "cpu_seconds": time.process_time() - cpu0}
    return write_shard(out, shard, [spec.to_json()], arrays, meta,
                       extra={"net_q": np.asarray(net_q, np.float32), "net_c": np.asarray(net_c, np.float32)})


def _proposer(cfg: OnPolicyConfig, ev) -> dict:
    return {"weights": str(cfg.weights), "weights_id": ev.weights_id, "model": ev.name, "n_points": ev.n_points,
            "crop_radius": ev.crop_radius, "precision": cfg.precision}


# -- a folder -----------------------------------------------------------------------------------------
def generate_onpolicy(cfg: OnPolicyConfig, out, workers: int = 1, threads: int = 1, progress: bool = True) -> dict:
    """Make (or resume) ``cfg.n_scenes`` on-policy scenes in ``out``; returns the manifest. The
    folder machinery is the generator's (``sim.dataset.resume_folder`` / ``run_shards``): a changed
    config is refused (``ConfigMismatch``), finished shards are skipped. ``workers`` 1 runs in this
    process (one network load for all scenes); more spawn a pool. ``threads``: torch threads each."""
    from sim.dataset import resume_folder, run_shards

    if not _is_int(workers) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    if not _is_int(threads) or threads < 1:
        raise ValueError(f"threads: expected an integer >= 1, got {threads!r}")
    ev = _evaluator(cfg)
    header = {"mix": MIX_RECORD, "proposer": _proposer(cfg, ev), "planner": cfg.planner()}
    man, camera, todo = resume_folder(out, cfg.identity(), cfg.n_scenes, 1, header, normalize=dict,
                                      code=pick_code_version())

    def postfix(man, new_picks, seconds):
        return {"picks": man["totals"]["n_grasps"], "s/pick": f"{seconds / new_picks:.1f}" if new_picks else "-"}

    return run_shards(out, man, todo, cfg.n_scenes, lambda k: (onpolicy_shard, (cfg, k, str(Path(out)), camera, threads)),
                      workers=workers, inline=workers == 1, progress=progress, postfix=postfix, desc="on-policy")
