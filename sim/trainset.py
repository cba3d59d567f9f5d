"""Dataset shards -> training batches (the bridge between ``sim.dataset`` and ``model.train``).

For every scene of a split the cloud is re-rendered from its stored ``SceneSpec`` (the shards hold
no clouds) and cached on disk, keyed by the spec and the hash of the rendering/labelling code, so
later runs and the other models skip PyBullet entirely. Crops are cut from the cached clouds on
the fly because they change every epoch:

* crop centre = centroid of the target object's mask points + uniform noise of up to 0.02 m per
  axis (paper, "Training Details"); validation uses the plain centroid;
* after cropping, one zero-mean Gaussian translation (sigma 0.005 m) shifts the crop points and
  every grasp of that crop together, so the crop is no longer exactly centred;
* the grasps of one object are split into groups of at most ``grasps_per_crop`` that share one
  crop (hence one encoding, as in the service); a batch holds ``crops_per_batch`` groups.

Batch ``b`` of epoch ``e`` is a pure function of ``(seed, e, b)``: resumed runs replay it exactly.
Grasps of objects with no visible point (fully occluded) have no crop and are dropped (counted in
``describe()``). Unlike the other ``sim`` modules this one imports torch (through ``model.train``).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.crop import make_crops
from model.pose import quat_to_matrix
from model.train import GraspBatch

__all__ = ["GraspTrainSet", "scene_cloud", "score_objects", "DEFAULT_CACHE", "TABLE_PLANE", "table_admissible_mask"]

log = logging.getLogger(__name__)

#: The simulated table's top face, z = 0 (``sim.world.World.add_table``), as ``[n, d]``: the support
#: plane a model with ``support_band`` leaves out of its crops (the cell sends the same plane).
TABLE_PLANE = (0.0, 0.0, 1.0, 0.0)

#: gitignored; override with EQUIGQ_CACHE.
DEFAULT_CACHE = Path(os.environ.get("EQUIGQ_CACHE", Path(__file__).resolve().parent.parent / "cache"))


def _cache_key(spec_json: str) -> str:
    from sim.dataset import code_version

    h = hashlib.sha256(spec_json.encode())
    h.update(code_version()["label_code_sha256"].encode())
    # The back-projection lives outside sim/ (the service shares it) but decides the cloud too.
    h.update((Path(__file__).resolve().parent.parent / "planners" / "camera.py").read_bytes())
    return h.hexdigest()[:20]


def _with_sensor(spec_json: str, sensor) -> str:
    if sensor is None:
        return spec_json
    from sim.scene import SceneSpec

    return SceneSpec.from_json(spec_json).with_sensor(sensor).to_json()


def table_admissible_mask(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(M,) bool: the grasps the planner's table test passes, for the table at z = 0."""
    from planners.admissibility import table_mask

    return ~table_mask(R, t, TABLE_PLANE)


def score_objects(ev, src: "GraspTrainSet", without_table: bool = False, progress: bool = False):
    """Yield ``(oi, encoding, result)`` per object of ``src``: its scene cloud cropped at its centroid
    and encoded once by ``ev`` (a ``model.evaluator.GraspEvaluator``) with the table plane, then all
    of its grasps (``src.objects[oi].grasps``) scored against that encoding. How ``equigq eval``
    scores a dataset, and every diagnostic that must agree with it. ``without_table``: the objects'
    points only (label >= 0), the clouds as rendered before camera v2."""
    it = range(len(src.objects))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"eval {ev.name}", unit="object", leave=False)
    for oi in it:
        rows = src.objects[oi].grasps
        pts, ctr = src.object_cloud(oi)
        if without_table:
            pts = pts[src.clouds[src.objects[oi].scene][1] >= 0]
        enc = ev.encode(pts, ctr[None], plane=TABLE_PLANE)
        yield oi, enc, ev.score(enc, src.R[rows], src.t[rows], crop=0)


def scene_cloud(spec_json: str, cache_dir: str | os.PathLike | None = DEFAULT_CACHE, world=None,
                sensor=None) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) float32 world frame, labels (N,) int32 object index, -1 for the table) of a
    stored scene, rendered once and then read from ``cache_dir/clouds`` (None: no cache).
    ``sensor``: a ``sim.world.CameraSpec`` to see the stored scene with instead of its own camera
    (same pose; e.g. data v1's 320x240 specs through the current camera)."""
    spec_json = _with_sensor(spec_json, sensor)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / "clouds" / f"{_cache_key(spec_json)}.npz"
        if path.exists():
            try:
                with np.load(path) as z:
                    return z["points"], z["labels"]
            except Exception as e:  # a torn file from a killed run: render again
                log.warning("re-rendering %s: %s", path.name, e)
    from sim.dataset import render_scene

    data = render_scene(spec_json, world)
    pts, lab = data.points.astype(np.float32), data.labels.astype(np.int32)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, points=pts, labels=lab)
        os.replace(tmp, path)
    return pts, lab


def _concatenate(parts: list[dict], dirs: list[Path]) -> dict:
    """``load_dataset`` results of several folders as one: the grasp columns concatenated, scene
    indices of each folder shifted past the previous folders' largest. One folder: itself."""
    offsets, off = [], 0
    for d in parts:
        offsets.append(off)
        keys = list(d["specs"]) + d["scene"].tolist()
        off += (max(keys) + 1) if keys else 0
    if len(parts) == 1:
        return {**parts[0], "manifests": [parts[0]["manifest"]], "scene_offsets": offsets}
    splits = {str(p): d["manifest"]["config"]["split"] for p, d in zip(dirs, parts)}
    if len(set(splits.values())) > 1:
        raise ValueError(f"data_dir: folders of different object splits {splits}; train on one split")
    cols = ("scene", "instance", "position", "quaternion", "successes", "trials", "collision", "sampler", "robustness")
    out = {k: np.concatenate([d[k] for d in parts]) for k in cols}
    out["scene"] = np.concatenate([d["scene"].astype(np.int64) + o for d, o in zip(parts, offsets)]).astype(np.int32)
    out["specs"] = {s + o: js for d, o in zip(parts, offsets) for s, js in d["specs"].items()}
    out["manifest"] = parts[0]["manifest"]
    out["manifests"] = [d["manifest"] for d in parts]
    out["scene_offsets"] = offsets
    return out


@dataclass
class _Object:
    scene: int
    instance: int
    centroid: np.ndarray  # (3,) mask centroid, world frame
    grasps: np.ndarray  # (G,) rows into the dataset arrays


class GraspTrainSet:
    """A dataset folder, or several concatenated, as a ``model.train.BatchSource``.

    ``data_dir``: one folder, or a list of folders (e.g. ``data/v2/train`` and an on-policy folder
    of ``equigq data onpolicy``), each verified on load; their grasps are concatenated in the given
    order and scene indices of later folders are shifted past the earlier ones' (so two folders'
    scene 0 stay two scenes). A one-folder list reads exactly as that folder alone. Folders of
    different object splits are refused (that would train on another split's objects).

    ``augment=True`` (training): perturbed crop centres, Gaussian translation, shuffled groups.
    ``augment=False`` (validation): centroid crops, one group per object (up to
    ``grasps_per_crop``), fixed order -- every epoch's batches are identical.
    ``max_grasps`` keeps a seeded random subset of objects until that many grasps (budgeted runs).
    ``table_admissible``: keep only the grasps that pass the planner's table test
    (``planners.admissibility``, default clearance, table z = 0): the poses the default planner
    can ask the network about; the others it drops before scoring.
    ``sensor`` (a ``sim.world.CameraSpec``): re-render every stored scene with this camera from its
    stored pose (None: each spec's own camera).
    ``repeat``: one integer >= 1 per folder, how many times each of its objects' grasps appear in an
    epoch (training only; default 1 each). An on-policy folder holds a few picks per object, so
    concatenated once it is ~1 % of the grasp samples; repeating it raises that share without
    repeating the generator's data. ``epoch_grasps`` counts the repeats, ``n_grasps`` does not.
    """

    def __init__(self, data_dir: str | os.PathLike | list[str | os.PathLike], n_points: int = 1024, crop_radius: float = 0.1, *,
                 grasps_per_crop: int = 32, crops_per_batch: int = 8, augment: bool = True, seed: int = 0,
                 center_noise: float = 0.02, translation_sigma: float = 0.005, max_grasps: int | None = None,
                 cache_dir: str | os.PathLike | None = DEFAULT_CACHE, progress: bool = False, sensor=None,
                 support_band: float = 0.0, table_admissible: bool = False,
                 repeat: list[int] | None = None) -> None:
        from sim.dataset import load_dataset

        if grasps_per_crop < 1 or crops_per_batch < 1:
            raise ValueError("grasps_per_crop and crops_per_batch must be >= 1")
        dirs = [data_dir] if isinstance(data_dir, (str, os.PathLike)) else list(data_dir)
        if not dirs:
            raise ValueError("data_dir: expected at least one dataset folder, got none")
        if repeat is None:
            repeat = [1] * len(dirs)
        repeat = list(repeat)
        if len(repeat) != len(dirs):
            raise ValueError(f"repeat: expected one count per folder ({len(dirs)}), got {len(repeat)}: {repeat}")
        if any(isinstance(r, bool) or not isinstance(r, (int, np.integer)) or r < 1 for r in repeat):
            raise ValueError(f"repeat: expected integers >= 1, got {repeat}")
        if not augment and any(r != 1 for r in repeat):
            raise ValueError(f"repeat: evaluation batches (augment=False) read every grasp once, got {repeat}")
        self.repeat = [int(r) for r in repeat]
        self.data_dirs = [Path(p) for p in dirs]
        if len({p.resolve() for p in self.data_dirs}) != len(self.data_dirs):
            raise ValueError(f"data_dir: a folder is given twice in {[str(p) for p in self.data_dirs]}")
        self.data_dir = self.data_dirs[0]
        self.n_points, self.crop_radius = n_points, crop_radius
        self.support_band = float(support_band)
        self.grasps_per_crop, self.crops_per_batch = grasps_per_crop, crops_per_batch
        self.augment, self.seed = augment, seed
        self.sensor = sensor
        self.center_noise, self.translation_sigma = center_noise, translation_sigma
        d = _concatenate([load_dataset(p) for p in self.data_dirs], self.data_dirs)
        self.manifest = d["manifest"]
        self.manifests = d["manifests"]
        self.scene_offsets = d["scene_offsets"]
        self.R = quat_to_matrix(d["quaternion"].astype(np.float64)).astype(np.float32) if len(d["scene"]) else \
            np.zeros((0, 3, 3), np.float32)
        self.t = d["position"].astype(np.float32)
        self.q = d["robustness"].astype(np.float32)
        self.c = d["collision"].astype(np.float32)
        self.scene_of, self.instance_of = d["scene"], d["instance"]
        self.specs = d["specs"]
        self.clouds: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.objects: list[_Object] = []
        self.dropped = 0
        from sim.world import World

        world = None
        scenes = sorted(np.unique(self.scene_of).tolist())
        it = scenes
        if progress:
            from tqdm import tqdm

            it = tqdm(scenes, desc=f"clouds {self.data_dir.name}", unit="scene", leave=False)
        try:
            for s in it:
                key = Path(cache_dir or ".") / "clouds" / f"{_cache_key(_with_sensor(self.specs[s], sensor))}.npz"
                if world is None and (cache_dir is None or not key.exists()):
                    world = World()
                pts, lab = scene_cloud(self.specs[s], cache_dir, world, sensor)
                self.clouds[s] = (pts, lab)
                rows = np.flatnonzero(self.scene_of == s)
                if table_admissible:
                    rows = rows[table_admissible_mask(self.R[rows], self.t[rows])]
                for inst in np.unique(self.instance_of[rows]).tolist():
                    g = rows[self.instance_of[rows] == inst]
                    mask = lab == inst
                    if not mask.any():
                        self.dropped += len(g)
                        continue
                    self.objects.append(_Object(s, int(inst), pts[mask].astype(np.float64).mean(0), g))
        finally:
            if world is not None:
                world.close()
        if max_grasps is not None and max_grasps < sum(len(o.grasps) for o in self.objects):
            order = np.random.default_rng([seed, 7]).permutation(len(self.objects))
            kept, total = [], 0
            for i in order:
                if total >= max_grasps:
                    break
                kept.append(self.objects[i])
                total += len(self.objects[i].grasps)
            self.objects = sorted(kept, key=lambda o: (o.scene, o.instance))
        self.n_grasps = int(sum(len(o.grasps) for o in self.objects))
        self.epoch_grasps = int(sum(len(o.grasps) * self._repeat_of(o) for o in self.objects))
        self._plans: dict[int, list[list[tuple[int, np.ndarray]]]] = {}

    def _repeat_of(self, o: _Object) -> int:
        """The repeat count of the folder that object ``o``'s scene came from."""
        folder = int(np.searchsorted(self.scene_offsets, o.scene, side="right")) - 1
        return self.repeat[folder]

    # -- BatchSource --------------------------------------------------------------------------------
    def _groups_fixed(self) -> list[tuple[int, np.ndarray]]:
        out = []
        for oi, o in enumerate(self.objects):
            for s in range(0, len(o.grasps), self.grasps_per_crop):
                out.append((oi, o.grasps[s : s + self.grasps_per_crop]))
        return out

    def plan(self, epoch: int) -> list[list[tuple[int, np.ndarray]]]:
        """Batches of epoch ``epoch``: lists of (object index, grasp rows) groups."""
        key = epoch if self.augment else 0
        if key not in self._plans:
            if self.augment:
                rng = np.random.default_rng([self.seed, key])
                groups = []
                for oi, o in enumerate(self.objects):
                    for _ in range(self._repeat_of(o)):
                        g = rng.permutation(o.grasps)
                        groups += [(oi, g[s : s + self.grasps_per_crop]) for s in range(0, len(g), self.grasps_per_crop)]
                groups = [groups[i] for i in rng.permutation(len(groups))]
            else:
                groups = self._groups_fixed()
            cpb = self.crops_per_batch
            self._plans = {key: [groups[s : s + cpb] for s in range(0, len(groups), cpb)]}  # keep one epoch
        return self._plans[key]

    def n_batches(self) -> int:
        # Group counts depend only on per-object grasp counts, so every epoch has as many batches.
        return len(self.plan(0))

    def batch(self, epoch: int, index: int) -> GraspBatch:
        groups = self.plan(epoch)[index]
        rng = np.random.default_rng([self.seed, epoch, index, 1]) if self.augment else None
        crops, idx, rows, shifts = [], [], [], []
        for k, (oi, g) in enumerate(groups):
            o = self.objects[oi]
            pts = self.clouds[o.scene][0]
            centre = o.centroid
            if rng is not None:
                centre = centre + rng.uniform(-self.center_noise, self.center_noise, 3)
            try:
                crop, ctr, _ = make_crops(pts, centre[None], self.crop_radius, self.n_points, plane=TABLE_PLANE,
                                          support_band=self.support_band)
            except ValueError:  # the perturbed centre left every point behind: use the centroid
                centre = o.centroid
                crop, ctr, _ = make_crops(pts, centre[None], self.crop_radius, self.n_points, plane=TABLE_PLANE,
                                          support_band=self.support_band)
            shift = rng.normal(0.0, self.translation_sigma, 3) if rng is not None else np.zeros(3)
            crops.append(crop[0] + shift.astype(np.float32))
            shifts.append(np.broadcast_to(ctr[0].astype(np.float64) - shift, (len(g), 3)))
            idx.append(np.full(len(g), k, np.int64))
            rows.append(g)
        rows_a = np.concatenate(rows)
        origin = np.concatenate(shifts)
        return GraspBatch(points=np.stack(crops).astype(np.float32), crop_index=np.concatenate(idx),
                          R=self.R[rows_a], t_rel=(self.t[rows_a] - origin).astype(np.float32), q=self.q[rows_a],
                          c=self.c[rows_a], grasp_id=rows_a.astype(np.int64))

    def describe(self) -> dict:
        tot = self.manifest.get("totals", {})
        many = {}
        if len(self.data_dirs) > 1:
            many = {"folders": [{"folder": str(p), "generation": m["config"], "code": m.get("code"),
                                 "n_grasps_in_folder": int(m.get("totals", {}).get("n_grasps", 0)),
                                 "scene_offset": off}
                                for p, m, off in zip(self.data_dirs, self.manifests, self.scene_offsets)]}
            tot = {"n_grasps": sum(f["n_grasps_in_folder"] for f in many["folders"])}
        return {"folder": str(self.data_dir) if len(self.data_dirs) == 1 else [str(p) for p in self.data_dirs],
                **many, "split": self.manifest["config"]["split"],
                "generation": self.manifest["config"], "code": self.manifest.get("code"),
                "n_scenes": len(self.clouds), "n_objects": len(self.objects), "n_grasps": self.n_grasps,
                **({"repeat": self.repeat, "epoch_grasps": self.epoch_grasps} if any(r != 1 for r in self.repeat)
                   else {}),
                "n_grasps_in_folder": int(tot.get("n_grasps", len(self.q))), "dropped_occluded": int(self.dropped),
                "positive_rate@0.5": float((self.q[np.concatenate([o.grasps for o in self.objects])] >= 0.5).mean())
                if self.objects else None,
                "n_points": self.n_points, "crop_radius": self.crop_radius, "grasps_per_crop": self.grasps_per_crop,
                "crops_per_batch": self.crops_per_batch, "augment": self.augment, "seed": self.seed,
                "center_noise": self.center_noise, "translation_sigma": self.translation_sigma,
                "sensor": None if self.sensor is None else self.sensor.sensor_dict()}

    # -- helpers for evaluation ------------------------------------------------------------------------
    def object_cloud(self, oi: int) -> tuple[np.ndarray, np.ndarray]:
        """(scene points (N, 3), crop centre (3,)) of object ``oi``: what ``GraspEvaluator.encode`` takes."""
        o = self.objects[oi]
        return self.clouds[o.scene][0], o.centroid.astype(np.float32)
