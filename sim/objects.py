"""Object sets, their fixed splits, and the paper's object-to-gripper scaling rule.

Two kinds of set:

* ``"pybullet"`` (default): what ``pip install pybullet`` ships in ``pybullet_data``, so it works
  offline. Ids ``random_urdfs/000`` ... ``random_urdfs/999`` (each a URDF whose collision mesh is a
  set of convex pieces) plus the named objects in ``NAMED_OBJECTS``.
  Splits by id, fixed forever (changing them leaks test objects into training):
  train = random_urdfs 000-699 (700 objects), val = 700-849 (150), test = 850-999 (150) plus
  every named object.
* any folder of ``.obj``/``.stl`` meshes (``MeshFolderSet``): each mesh is checked (a bad one is
  skipped with a logged reason), decomposed into convex pieces with PyBullet's V-HACD (offline),
  cached under ``$EQUIGQ_CACHE`` (default ``~/.cache/equigq``), and wrapped in a URDF. Split by a
  hash of the file stem: 70 % train, 15 % val, 15 % test, stable when files are added.

Scaling (experiment.tex): an object whose middle extent exceeds the 0.08 m opening is scaled
uniformly so that its middle extent lies in [0.5, 0.8] x 0.08 m; the factor is drawn once per
object id from a seeded generator, so an object has the same size in every scene.
"""
from __future__ import annotations

import functools
import hashlib
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from sim.world import DATA_PATH

__all__ = ["ObjectInfo", "ObjectSet", "PybulletSet", "MeshFolderSet", "load_object_set", "paper_scale",
           "NAMED_OBJECTS", "SPLITS", "GRIPPER_OPENING"]

log = logging.getLogger(__name__)

GRIPPER_OPENING = 0.08
SPLITS = ("train", "val", "test")
#: id -> URDF path relative to pybullet_data. All are test objects (never trained on).
NAMED_OBJECTS = {
    "duck": "duck_vhacd.urdf",
    "teddy": "teddy_vhacd.urdf",
    "lego": "lego/lego.urdf",
    "jenga": "jenga/jenga.urdf",
    "mug": "objects/mug.urdf",
    "cube_small": "cube_small.urdf",
    "soccerball": "soccerball.urdf",
}


@dataclass(frozen=True)
class ObjectInfo:
    """One object at scale 1: ``extents`` (3,) sorted ascending, metres, of its collision geometry
    in its own frame; ``volume`` m^3 (sum over convex pieces, which overlap little for V-HACD
    output); ``scale`` the paper-rule factor used in scenes."""

    object_id: str
    urdf: str
    extents: tuple[float, float, float]
    volume: float
    scale: float


def paper_scale(middle_extent: float, rng: np.random.Generator, opening: float = GRIPPER_OPENING) -> float:
    """The object-to-gripper rule: objects with middle extent > opening get scaled so that it lies in
    [0.5, 0.8] x opening; smaller objects keep scale 1."""
    if not (middle_extent > 0 and np.isfinite(middle_extent)):
        raise ValueError(f"middle_extent: expected a positive finite length, got {middle_extent}")
    if middle_extent <= opening:
        return 1.0
    return float(rng.uniform(0.5, 0.8) * opening / middle_extent)


def _id_seed(object_id: str) -> int:
    return int.from_bytes(hashlib.sha256(object_id.encode()).digest()[:8], "little")


def _obj_pieces(path: str) -> list[np.ndarray]:
    """Vertices of a Wavefront .obj, one (V,3) array per ``o``/``g`` group (V-HACD pieces)."""
    pieces, cur = [], []
    with open(path, errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                cur.append([float(x) for x in line.split()[1:4]])
            elif (line.startswith("o ") or line.startswith("g ")) and cur:
                pieces.append(np.asarray(cur))
                cur = []
    if cur:
        pieces.append(np.asarray(cur))
    # Some shipped meshes carry 'nan' vertices (unused by any face); they would poison the hull.
    pieces = [p[np.isfinite(p).all(axis=1)] for p in pieces]
    return [p for p in pieces if len(p)]


def _hull_volume(v: np.ndarray) -> float:
    try:
        return float(ConvexHull(v).volume) if len(v) >= 4 else 0.0
    except QhullError:  # flat piece
        return 0.0


def measure_urdf(urdf: str) -> tuple[tuple[float, float, float], float]:
    """(sorted extents, volume) of a URDF's collision geometry at scale 1, read from its meshes
    and primitives (boxes, spheres, cylinders), so that no physics client is needed."""
    text = Path(urdf).read_text()
    verts, volume = [], 0.0
    for m in re.finditer(r"<collision>(.*?)</collision>", text, re.S):
        block = m.group(1)
        org = re.search(r'<origin[^>]*xyz="([^"]+)"', block)
        off = np.array([float(x) for x in org.group(1).split()]) if org else np.zeros(3)
        mesh = re.search(r'<mesh[^>]*filename="([^"]+)"(?:[^>]*scale="([^"]+)")?', block)
        box = re.search(r'<box[^>]*size="([^"]+)"', block)
        sph = re.search(r'<sphere[^>]*radius="([^"]+)"', block)
        cyl = re.search(r'<cylinder[^>]*length="([^"]+)"[^>]*radius="([^"]+)"', block) or \
            re.search(r'<cylinder[^>]*radius="([^"]+)"[^>]*length="([^"]+)"', block)
        if mesh:
            fn = mesh.group(1).replace("package://", "")
            path = fn if os.path.isabs(fn) else os.path.join(os.path.dirname(urdf), fn)
            sc = np.array([float(x) for x in mesh.group(2).split()]) if mesh.group(2) else np.ones(3)
            for piece in _obj_pieces(path):
                piece = piece * sc + off
                verts.append(piece)
                volume += _hull_volume(piece)
        elif box:
            s = np.array([float(x) for x in box.group(1).split()])
            verts.append(off + np.array([-s / 2, s / 2]))
            volume += float(np.prod(s))
        elif sph:
            r = float(sph.group(1))
            verts.append(off + np.array([[-r] * 3, [r] * 3]))
            volume += 4 / 3 * np.pi * r ** 3
        elif cyl:
            a, b = (float(cyl.group(1)), float(cyl.group(2)))
            length, r = (a, b) if "length" in cyl.group(0).split("radius")[0] else (b, a)
            verts.append(off + np.array([[-r, -r, -length / 2], [r, r, length / 2]]))
            volume += np.pi * r * r * length
    if not verts:
        raise ValueError(f"urdf: no usable collision geometry (no finite vertices) in {urdf}")
    v = np.concatenate(verts)
    ext = np.sort(v.max(0) - v.min(0))
    return (float(ext[0]), float(ext[1]), float(ext[2])), float(volume)


class ObjectSet:
    """Maps object ids to URDFs and splits. Subclasses fill ``_urdfs`` and ``_split_of``."""

    name: str = ""

    def __init__(self):
        self._urdfs: dict[str, str] = {}
        self.skipped: dict[str, str] = {}  # object id -> why it is unusable

    def ids(self, split: str | None = None) -> list[str]:
        if split is not None and split not in SPLITS:
            raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
        return sorted(i for i in self._urdfs if split is None or self.split_of(i) == split)

    def split_of(self, object_id: str) -> str:
        raise NotImplementedError

    def usable_ids(self, split: str | None = None) -> list[str]:
        """``ids(split)`` minus objects whose geometry is broken (each logged once with the reason)."""
        out = []
        for i in self.ids(split):
            try:
                self.info(i)
                out.append(i)
            except ValueError as e:
                if i not in self.skipped:
                    self.skipped[i] = str(e)
                    log.warning("skipping object %s: %s", i, e)
        return out

    @functools.lru_cache(maxsize=None)
    def info(self, object_id: str) -> ObjectInfo:
        if object_id not in self._urdfs:
            raise ValueError(f"object_id: {object_id!r} is not in object set {self.name!r}")
        urdf = self._urdfs[object_id]
        ext, vol = measure_urdf(urdf)
        if vol <= 1e-9:
            raise ValueError(f"object_id: {object_id!r} has zero collision volume")
        scale = paper_scale(ext[1], np.random.default_rng(_id_seed(object_id)))
        return ObjectInfo(object_id, urdf, ext, vol, scale)

    def __hash__(self) -> int:
        return hash(self.name)


class PybulletSet(ObjectSet):
    name = "pybullet"

    def __init__(self):
        super().__init__()
        for i in range(1000):
            self._urdfs[f"random_urdfs/{i:03d}"] = os.path.join(DATA_PATH, "random_urdfs", f"{i:03d}", f"{i:03d}.urdf")
        for k, rel in NAMED_OBJECTS.items():
            path = os.path.join(DATA_PATH, rel)
            if os.path.exists(path):
                self._urdfs[k] = path

    def split_of(self, object_id: str) -> str:
        if object_id.startswith("random_urdfs/"):
            n = int(object_id.split("/")[1])
            return "train" if n < 700 else "val" if n < 850 else "test"
        if object_id in self._urdfs:
            return "test"
        raise ValueError(f"object_id: {object_id!r} is not in object set 'pybullet'")


_MESH_URDF = """<?xml version="1.0"?>
<robot name="{name}">
  <link name="base">
    <contact><lateral_friction value="1.0"/><rolling_friction value="0.0"/></contact>
    <inertial><origin xyz="0 0 0"/><mass value="0.1"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
    <visual><geometry><mesh filename="{visual}"/></geometry></visual>
    <collision><geometry><mesh filename="{collision}"/></geometry></collision>
  </link>
</robot>
"""


def cache_dir() -> Path:
    d = Path(os.environ.get("EQUIGQ_CACHE", Path.home() / ".cache" / "equigq"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def check_mesh(path: str) -> str | None:
    """None when the mesh is usable, else the reason it is not (empty, non-manifold, zero volume)."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.vertices) == 0 or len(mesh.triangles) == 0:
        return "empty mesh (no vertices or triangles)"
    v = np.asarray(mesh.vertices)
    if not np.all(np.isfinite(v)):
        return "non-finite vertex coordinates"
    mesh.remove_duplicated_vertices()
    if not mesh.is_edge_manifold(allow_boundary_edges=True):
        return "non-manifold edges"
    if _hull_volume(v) <= 1e-12:
        return "zero volume (flat or degenerate)"
    return None


def convex_decomposition(mesh_path: str) -> Path:
    """V-HACD pieces of a mesh as a multi-object .obj, cached by content hash (V-HACD is slow)."""
    import open3d as o3d

    from sim.world import World

    data = Path(mesh_path).read_bytes()
    key = hashlib.sha256(data).hexdigest()[:16]
    out = cache_dir() / "vhacd" / f"{key}.obj"
    if out.exists() and out.stat().st_size > 0:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    src = str(mesh_path)
    if not src.lower().endswith(".obj"):  # V-HACD reads .obj only
        src = str(out.with_suffix(".src.obj"))
        o3d.io.write_triangle_mesh(src, o3d.io.read_triangle_mesh(str(mesh_path)))
    tmp = out.with_suffix(f".{os.getpid()}.tmp.obj")
    with World() as world:  # a private client: V-HACD needs no bodies
        world.p.vhacd(src, str(tmp), str(out.with_suffix(".log")))
    if not tmp.exists() or tmp.stat().st_size == 0:
        raise ValueError(f"mesh_path: V-HACD produced nothing for {mesh_path}")
    os.replace(tmp, out)
    return out


class MeshFolderSet(ObjectSet):
    """Every ``.obj``/``.stl`` under ``folder``; ids are ``<folder name>/<file stem>``."""

    def __init__(self, folder: str | os.PathLike):
        super().__init__()
        folder = Path(folder)
        if not folder.is_dir():
            raise ValueError(f"folder: {folder} is not a directory")
        self.name = str(folder.resolve())
        for mesh in sorted(p for p in folder.rglob("*") if p.suffix.lower() in (".obj", ".stl")):
            oid = f"{folder.name}/{mesh.stem}"
            if mesh.name.endswith(".src.obj"):
                continue
            try:
                reason = check_mesh(str(mesh))
                if reason is None:
                    self._urdfs[oid] = self._make_urdf(mesh)
            except Exception as e:  # a broken file must not stop the set from loading
                reason = f"{type(e).__name__}: {e}"
            if reason is not None:
                self.skipped[oid] = reason
                log.warning("skipping mesh %s: %s", mesh, reason)

    @staticmethod
    def _make_urdf(mesh: Path) -> str:
        col = convex_decomposition(str(mesh))
        visual = str(mesh.resolve()) if mesh.suffix.lower() == ".obj" else str(col)
        urdf = col.with_suffix(".urdf")
        urdf.write_text(_MESH_URDF.format(name=mesh.stem, visual=visual, collision=str(col)))
        return str(urdf)

    def split_of(self, object_id: str) -> str:
        h = _id_seed(object_id.split("/", 1)[-1]) % 100
        return "train" if h < 70 else "val" if h < 85 else "test"


@functools.lru_cache(maxsize=8)
def load_object_set(name: str = "pybullet") -> ObjectSet:
    """``"pybullet"`` or a folder path."""
    if name == "pybullet":
        return PybulletSet()
    return MeshFolderSet(name)
