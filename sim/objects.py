"""Object sets, their fixed splits, and the paper's object-to-gripper scaling rule.

Named sets (``load_object_set(name)``):

* ``"pybullet"`` (default): what ``pip install pybullet`` ships in ``pybullet_data``, so it works
  offline. Ids ``random_urdfs/000`` ... ``random_urdfs/999`` (each a URDF whose collision mesh is a
  set of convex pieces) plus the named objects in ``NAMED_OBJECTS``.
  Splits by id, fixed forever (changing them leaks test objects into training):
  train = random_urdfs 000-699 (700 objects), val = 700-849 (150), test = 850-999 (150) plus
  every named object.
* ``"household"``: the 303 household items of ``data/objects/household`` (VGN benchmark training
  objects via Edge-Grasp-Network, MIT; attribution in that folder's README), 417 URDFs: ids
  ``household/pile/<name>`` (303) and ``household/packed/<name>`` (114 of the same items at
  1.0-2.7x the size, median 1.5x). Split by ``<name>`` (``hash_split``: 70 % train, 15 % val,
  15 % test; 217 / 41 / 45 items), so both sizes of an item always share a split. Each URDF's own convex collision pieces are used as they
  are (no V-HACD); its mass is a placeholder like every set's (scenes set density x volume).
* ``"household-collision"``: ``"household"`` with each object rendered as its collision pieces, so
  the camera sees the surface the fingers hit (``HouseholdCollisionSet``; a diagnostic cell).
* ``"mixed"``: ``"pybullet"`` + ``"household"``, each id keeping its own set's split and scale (the
  data-generation set; drawing ids uniformly, about 30 % of train instances are household items).

Any other name is a folder (``MeshFolderSet``): each ``.urdf`` in it is an object taken as it is
(the meshes it names are not objects of their own); each other ``.obj``/``.stl`` mesh is checked
(a bad one is skipped with a logged reason), used as its own collision geometry when it already is
a set of closed convex pieces (a multi-object .obj such as V-HACD writes), else decomposed with
PyBullet's V-HACD in a child process (``convex_decomposition``: a crash or a timeout skips that mesh
instead of killing the run), cached under ``$EQUIGQ_CACHE`` (default ``~/.cache/equigq``), and
wrapped in a URDF. Split by ``hash_split`` of the file stem, stable when files are added. A folder
literally named like a set is reached as ``./household``.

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
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from sim.world import DATA_PATH

__all__ = ["ObjectInfo", "ObjectSet", "PybulletSet", "HouseholdSet", "HouseholdCollisionSet", "MixedSet", "MeshFolderSet", "load_object_set",
           "paper_scale", "hash_split", "convex_decomposition", "run_vhacd", "is_convex_pieces", "NAMED_OBJECTS",
           "SPLITS", "GRIPPER_OPENING", "HOUSEHOLD_DIR", "SET_NAMES", "render_mismatch"]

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


def hash_split(key: str) -> str:
    """70 / 15 / 15 % train / val / test from a stable hash of ``key`` (sha256, not Python's salted
    ``hash``), so a split never depends on which other objects exist."""
    h = _id_seed(key) % 100
    return "train" if h < 70 else "val" if h < 85 else "test"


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


#: data/objects/household/README.md: ``<version>_train/<name>.urdf`` for each version.
HOUSEHOLD_DIR = Path(__file__).resolve().parent.parent / "data" / "objects" / "household"
HOUSEHOLD_VERSIONS = ("pile", "packed")


class HouseholdSet(ObjectSet):
    """The household URDFs (module docstring); ``item(id)`` is the name both versions share."""

    name = "household"

    def __init__(self, root: str | os.PathLike = HOUSEHOLD_DIR):
        super().__init__()
        root = Path(root)
        for version in HOUSEHOLD_VERSIONS:
            for urdf in sorted((root / f"{version}_train").glob("*.urdf")):
                self._urdfs[f"household/{version}/{urdf.stem}"] = str(urdf)
        if not self._urdfs:
            raise ValueError(f"root: no URDFs in {root}/{{{','.join(HOUSEHOLD_VERSIONS)}}}_train")

    @staticmethod
    def item(object_id: str) -> str:
        return object_id.rsplit("/", 1)[-1]

    def split_of(self, object_id: str) -> str:
        if object_id not in self._urdfs:
            raise ValueError(f"object_id: {object_id!r} is not in object set 'household'")
        # By item, not by id: the packed copy of a validation item must not be a training object.
        return hash_split(self.item(object_id))


class HouseholdCollisionSet(HouseholdSet):
    """The household set with each object's convex collision pieces as its visual mesh too, so the
    camera renders the surface the fingers hit, as it does for the pybullet set (whose URDFs name one
    mesh for both). The VGN meshes' ``_collision.obj`` lies up to several mm outside the textured
    ``_visual.obj`` in places, where no camera can see it (clients/replay/RESULTS.md R). Same ids,
    splits, scales and scenes as ``household``: only what is rendered differs. The derived URDFs
    live under ``cache_dir()``."""

    name = "household-collision"

    def __init__(self, root: str | os.PathLike = HOUSEHOLD_DIR):
        super().__init__(root)
        out = cache_dir() / "household-collision"
        for oid, urdf in list(self._urdfs.items()):
            self._urdfs[oid] = str(_collision_rendered(Path(urdf), out / oid.split("/")[1]))


def _collision_rendered(urdf: Path, out_dir: Path) -> Path:
    """A copy of ``urdf`` whose visual and collision meshes are both its collision mesh (absolute
    paths); written once, atomically, so parallel runs can share the cache."""
    text = urdf.read_text()
    m = re.search(r'<collision>.*?<mesh[^>]*filename="([^"]+)"', text, re.S)
    if m is None:
        raise ValueError(f"urdf: no collision mesh in {urdf}")
    col = m.group(1) if os.path.isabs(m.group(1)) else str((urdf.parent / m.group(1)).resolve())
    derived = text
    for tag in ("visual", "collision"):
        derived = re.sub(rf'(<{tag}>.*?<mesh[^>]*filename=")[^"]+(")', lambda k: k.group(1) + col + k.group(2),
                         derived, count=1, flags=re.S)
    dst = out_dir / urdf.name
    if not dst.exists() or dst.read_text() != derived:
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = dst.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(derived)
        os.replace(tmp, dst)
    return dst


class MixedSet(ObjectSet):
    """The union of ``parts`` (default pybullet + household); each id keeps its part's split, and its
    scale, which is seeded by the id alone, so a mixed scene has the same objects as the parts'."""

    name = "mixed"

    def __init__(self, parts: tuple[ObjectSet, ...] | None = None):
        super().__init__()
        self.parts = parts if parts is not None else (PybulletSet(), HouseholdSet())
        self._part_of: dict[str, ObjectSet] = {}
        for part in self.parts:
            for oid, urdf in part._urdfs.items():
                if oid in self._urdfs:
                    raise ValueError(f"parts: object id {oid!r} is in two of them")
                self._urdfs[oid] = urdf
                self._part_of[oid] = part
            self.skipped.update(part.skipped)

    def split_of(self, object_id: str) -> str:
        if object_id not in self._part_of:
            raise ValueError(f"object_id: {object_id!r} is not in object set 'mixed'")
        return self._part_of[object_id].split_of(object_id)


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


#: seconds one V-HACD child may run (``$EQUIGQ_VHACD_TIMEOUT`` overrides); a simple shape takes ~1-15 s.
VHACD_TIMEOUT_S = 300.0
#: Fault injection for tests, never set in normal use: ``"segv:<mesh file name>"`` makes the V-HACD
#: child for that mesh kill itself with SIGSEGV before decomposing (what V-HACD itself does on some
#: inputs), ``"hang:<mesh file name>"`` makes it sleep past any timeout.
FAULT_ENV = "EQUIGQ_VHACD_INJECT_FAULT"

# Only pybullet is imported in the child: starting it costs ~0.1 s, not the project's imports.
_VHACD_CHILD = """
import os, signal, sys, time
src, out, log, fault = sys.argv[1:5]
if fault == "segv":
    os.kill(os.getpid(), signal.SIGSEGV)
elif fault == "hang":
    time.sleep(1e9)
import pybullet as p
p.connect(p.DIRECT)
p.vhacd(src, out, log)
"""


def _vhacd_timeout(timeout: float | None) -> float:
    name = "vhacd_timeout"
    if timeout is None:
        raw = os.environ.get("EQUIGQ_VHACD_TIMEOUT")
        if raw is None:
            return VHACD_TIMEOUT_S
        name = "EQUIGQ_VHACD_TIMEOUT"
        try:
            timeout = float(raw)
        except ValueError:
            raise ValueError(f"{name}: expected seconds, got {raw!r}") from None
    if not (np.isfinite(timeout) and timeout > 0):
        raise ValueError(f"{name}: expected a positive number of seconds, got {timeout}")
    return float(timeout)


def _injected_fault(mesh_path: str) -> str:
    spec = os.environ.get(FAULT_ENV, "")
    kind, _, target = spec.partition(":")
    if not spec:
        return ""
    if kind not in ("segv", "hang") or not target:
        raise ValueError(f"{FAULT_ENV}: expected 'segv:<file name>' or 'hang:<file name>', got {spec!r}")
    return kind if Path(mesh_path).name == target else ""


def _read_triangles(path: str) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.triangles, dtype=np.int64)


def _write_plain_obj(v: np.ndarray, f: np.ndarray, dst: Path) -> None:
    lines = [f"v {a!r} {b!r} {c!r}\n" for a, b, c in v.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f.tolist()]
    dst.write_text("".join(lines))


def _obj_groups(path: str) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """(vertices, triangles) of each piece of an .obj, pieces cut where ``_obj_pieces`` cuts them
    (so ``measure_urdf`` measures what PyBullet builds, one hull per ``o``/``g`` group); None when a
    piece's faces use another piece's vertices or a piece has no faces (then they differ)."""
    verts: list[list[float]] = []
    groups: list[list] = [[0, []]]  # [first vertex index, triangles with global indices]
    with open(path, errors="replace") as fh:
        for line in fh:
            tok = line.split()
            if not tok:
                continue
            if tok[0] == "v":
                verts.append([float(x) for x in tok[1:4]])
            elif tok[0] in ("o", "g") and len(verts) > groups[-1][0]:
                groups.append([len(verts), []])
            elif tok[0] == "f":
                idx = [int(t.split("/")[0]) for t in tok[1:]]
                idx = [k - 1 if k > 0 else len(verts) + k for k in idx]
                groups[-1][1] += [(idx[0], idx[j], idx[j + 1]) for j in range(1, len(idx) - 1)]
    v = np.asarray(verts, dtype=float).reshape(-1, 3)
    out = []
    for g, (lo, tris) in enumerate(groups):
        hi = groups[g + 1][0] if g + 1 < len(groups) else len(v)
        if hi == lo and not tris:
            continue
        f = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
        if len(f) == 0 or f.min() < lo or f.max() >= hi:
            return None
        out.append((v[lo:hi], f - lo))
    return out


def _closed_convex(v: np.ndarray, f: np.ndarray, rtol: float) -> bool:
    if len(v) < 4 or not np.isfinite(v).all():
        return False
    # Coincident vertices (seams) would read as open boundary edges.
    uv, inv = np.unique(v, axis=0, return_inverse=True)
    f = inv.reshape(-1)[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    if len(f) < 4:
        return False
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    if not np.all(counts == 2):
        return False
    a, b, c = uv[f[:, 0]], uv[f[:, 1]], uv[f[:, 2]]
    enclosed = abs(float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)
    hull = _hull_volume(uv)
    # A closed surface enclosing its whole hull is that hull: nothing V-HACD could improve.
    return hull > 0 and abs(enclosed - hull) <= rtol * hull


def is_convex_pieces(mesh_path: str | os.PathLike, rtol: float = 0.01) -> bool:
    """True when every piece of the mesh (``o``/``g`` group of an .obj; the whole mesh otherwise) is a
    closed surface whose enclosed volume is its convex hull's within ``rtol``, i.e. the mesh
    already is what V-HACD would make of it."""
    if not (0 <= rtol < 1):
        raise ValueError(f"rtol: expected 0 <= rtol < 1, got {rtol}")
    path = str(mesh_path)
    try:
        groups = _obj_groups(path) if path.lower().endswith(".obj") else [_read_triangles(path)]
    except (ValueError, IndexError):  # a line this reader cannot parse: let V-HACD's reader try
        return False
    return bool(groups) and all(_closed_convex(v, f, rtol) for v, f in groups)


def run_vhacd(src: str | os.PathLike, dst: str | os.PathLike, timeout: float | None = None,
              fault: str = "") -> None:
    """PyBullet's V-HACD on the .obj ``src`` exactly as it is, writing ``dst``, in a child process,
    so that its crashes (it segfaults on some inputs) and hangs cost one mesh, not the run. A crash,
    a timeout (``timeout`` s, default ``$EQUIGQ_VHACD_TIMEOUT`` or ``VHACD_TIMEOUT_S``) or an empty
    result raises ValueError with the reason. ``fault``: see ``FAULT_ENV``."""
    timeout = _vhacd_timeout(timeout)
    if fault not in ("", "segv", "hang"):
        raise ValueError(f"fault: expected '', 'segv' or 'hang', got {fault!r}")
    dst = Path(dst)
    tmp = dst.with_suffix(f".{os.getpid()}.tmp.obj")
    cmd = [sys.executable, "-c", _VHACD_CHILD, str(src), str(tmp), str(dst.with_suffix(".log")), fault]
    try:
        try:
            res = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise ValueError(f"src: V-HACD ran past its {timeout:g} s timeout "
                             "(EQUIGQ_VHACD_TIMEOUT sets it)") from None
        if res.returncode != 0:
            rc = res.returncode
            how = (f"killed by {signal.Signals(-rc).name} (exit status {128 - rc} in a shell)" if rc < 0
                   else f"exit status {rc}")
            err = res.stderr.decode(errors="replace").strip().splitlines()
            raise ValueError(f"src: V-HACD crashed: child process {how}"
                             + (f"; stderr: {err[-1][:200]}" if err else ""))
        if not tmp.exists() or tmp.stat().st_size == 0:
            raise ValueError("src: V-HACD produced nothing")
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)


def convex_decomposition(mesh_path: str, timeout: float | None = None) -> Path:
    """V-HACD pieces of a mesh as a multi-object .obj, cached by content hash (V-HACD is slow).
    Runs through ``run_vhacd`` (a child process): a crash or a timeout raises ValueError naming
    the mesh and the reason."""
    timeout = _vhacd_timeout(timeout)
    data = Path(mesh_path).read_bytes()
    key = hashlib.sha256(data).hexdigest()[:16]
    out = cache_dir() / "vhacd" / f"{key}.obj"
    if out.exists() and out.stat().st_size > 0:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    # V-HACD's own .obj reader segfaults on a face line that ends in a space (as every household
    # collision mesh's does) and reads no .stl: it only ever gets a plain v/f file written here.
    src = out.with_suffix(".src.obj")
    _write_plain_obj(*_read_triangles(str(mesh_path)), src)
    try:
        run_vhacd(src, out, timeout, _injected_fault(mesh_path))
    except ValueError as e:
        raise ValueError(f"mesh_path: {mesh_path}: {str(e).removeprefix('src: ')}") from None
    return out


def _urdf_files(urdf: Path) -> set[Path]:
    """Resolved paths of the files a URDF names (its meshes)."""
    text = urdf.read_text(errors="replace")
    out = set()
    for fn in re.findall(r'filename="([^"]+)"', text):
        fn = fn.replace("package://", "")
        out.add((Path(fn) if os.path.isabs(fn) else urdf.parent / fn).resolve())
    return out


class MeshFolderSet(ObjectSet):
    """Every ``.urdf`` and every other ``.obj``/``.stl`` under ``folder`` (module docstring); ids are
    ``<folder name>/<file stem>``, the first file in sorted order keeping an id (a later file with
    the same stem is skipped, keyed by its path). ``collision[id]`` says where an object's collision
    geometry comes from: ``"urdf"`` (its own), ``"as is"`` (the mesh already is convex pieces) or
    ``"vhacd"``. ``vhacd_timeout``: seconds per mesh (default ``$EQUIGQ_VHACD_TIMEOUT`` or 300)."""

    def __init__(self, folder: str | os.PathLike, vhacd_timeout: float | None = None):
        super().__init__()
        folder = Path(folder)
        if not folder.is_dir():
            raise ValueError(f"folder: {folder} is not a directory")
        self.vhacd_timeout = _vhacd_timeout(vhacd_timeout)
        self.name = str(folder.resolve())
        self.collision: dict[str, str] = {}
        files = sorted(p for p in folder.rglob("*") if p.is_file())
        urdfs = [p for p in files if p.suffix.lower() == ".urdf"]
        named: set[Path] = set()
        for urdf in urdfs:
            oid = f"{folder.name}/{urdf.stem}"
            if self._taken(oid, urdf, folder):
                continue
            try:
                refs = _urdf_files(urdf)
                named |= refs
                missing = sorted(str(r) for r in refs if not r.is_file())
                reason = f"names missing files: {', '.join(missing)}" if missing else None
            except OSError as e:
                reason = f"{type(e).__name__}: {e}"
            if reason is None:
                self._urdfs[oid], self.collision[oid] = str(urdf), "urdf"
            else:
                self.skipped[oid] = reason
                log.warning("skipping URDF %s: %s", urdf, reason)
        for mesh in files:
            if mesh.suffix.lower() not in (".obj", ".stl") or mesh.name.endswith(".src.obj") \
                    or mesh.resolve() in named:
                continue
            oid = f"{folder.name}/{mesh.stem}"
            if self._taken(oid, mesh, folder):
                continue
            try:
                # Convex pieces are checked piece by piece (closed, finite, with volume): checking the
                # union as check_mesh does would call pieces that share a vertex non-manifold.
                convex = is_convex_pieces(mesh)
                reason = None if convex else check_mesh(str(mesh))
                if reason is None:
                    self._urdfs[oid], self.collision[oid] = self._make_urdf(mesh, convex)
            except Exception as e:  # a broken file (or a V-HACD crash) must not stop the set from loading
                reason = f"{type(e).__name__}: {e}"
            if reason is not None:
                self.skipped[oid] = reason
                log.warning("skipping mesh %s: %s", mesh, reason)

    def _taken(self, oid: str, path: Path, folder: Path) -> bool:
        if oid not in self._urdfs and oid not in self.skipped:
            return False
        key = str(path.relative_to(folder))
        self.skipped[key] = f"duplicate id {oid!r}: an earlier file has the same stem"
        log.warning("skipping %s: %s", path, self.skipped[key])
        return True

    def _make_urdf(self, mesh: Path, convex: bool) -> tuple[str, str]:
        is_obj = mesh.suffix.lower() == ".obj"
        if convex:
            key = hashlib.sha256(str(mesh.resolve()).encode() + mesh.read_bytes()).hexdigest()[:16]
            d = cache_dir() / "as_is"
            d.mkdir(parents=True, exist_ok=True)
            col = mesh.resolve()
            if not is_obj:  # .obj is what measure_urdf reads and what PyBullet hulls piece by piece
                col = d / f"{key}.obj"
                _write_plain_obj(*_read_triangles(str(mesh)), col)
            urdf, how = d / f"{key}.urdf", "as is"
        else:
            col = convex_decomposition(str(mesh), self.vhacd_timeout)
            urdf, how = col.with_suffix(".urdf"), "vhacd"
        visual = str(mesh.resolve()) if is_obj else str(col)
        urdf.write_text(_MESH_URDF.format(name=mesh.stem, visual=visual, collision=str(col)))
        return str(urdf), how

    def split_of(self, object_id: str) -> str:
        return hash_split(object_id.split("/", 1)[-1])


def render_mismatch(object_set: ObjectSet, object_id: str, n_rays: int = 2000) -> dict[str, float]:
    """How far (m) an object's collision surface lies from the mesh the camera renders, at its scene
    scale: ``n_rays`` rays from a sphere around it towards its centre hit the collision geometry
    (PyBullet's ray test, the surface a finger meets from outside), and each hit is measured to the
    visual meshes (``Body.visual_distance``). {"median", "p95", "max"}; zeros when the URDF names one
    mesh for both (the pybullet set's random_urdfs)."""
    from sim.world import World

    info = object_set.info(object_id)
    world = World()
    try:
        body = world.load_urdf(info.urdf, scale=info.scale)
        lo, hi = body.aabb()
        c, r = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
        k = np.arange(n_rays) + 0.5  # a Fibonacci sphere: even directions, no random draw
        z = 1 - 2 * k / n_rays
        phi = np.pi * (1 + 5 ** 0.5) * k
        d = np.c_[np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z]
        hits = world.p.rayTestBatch((c + r * d).tolist(), np.repeat(c[None], n_rays, 0).tolist())
        pts = np.array([h[3] for h in hits if h[0] == body.uid])
        if len(pts) == 0:
            raise ValueError(f"object_id: {object_id!r}: no ray hit its collision geometry")
        dist = body.visual_distance(pts)
        if not np.all(np.isfinite(dist)):
            raise ValueError(f"object_id: {object_id!r} has no visual mesh")
    finally:
        world.close()
    return {"median": float(np.median(dist)), "p95": float(np.percentile(dist, 95)), "max": float(dist.max())}


#: names ``load_object_set`` resolves before treating its argument as a folder.
SET_NAMES = ("pybullet", "household", "mixed", "household-collision")


@functools.lru_cache(maxsize=8)
def load_object_set(name: str = "pybullet") -> ObjectSet:
    """One of ``SET_NAMES`` or a folder path (module docstring)."""
    if name == "pybullet":
        return PybulletSet()
    if name == "household":
        return HouseholdSet()
    if name == "mixed":
        return MixedSet()
    if name == "household-collision":
        return HouseholdCollisionSet()
    return MeshFolderSet(name)
