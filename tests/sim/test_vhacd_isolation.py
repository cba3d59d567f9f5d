"""Mesh folders cannot be killed by V-HACD: it runs in a child process, a crash or a hang there
skips that one mesh with its reason, and meshes that already are convex pieces (or a URDF's own
collision mesh) never reach it. Real V-HACD, real child processes, real PyBullet."""
from __future__ import annotations

import logging
import shutil
import time

import numpy as np
import pytest

from sim.objects import FAULT_ENV, HOUSEHOLD_DIR, MeshFolderSet, is_convex_pieces, run_vhacd
from sim.world import World

#: an L-shaped prism (not convex): V-HACD makes two pieces of it in ~1.5 s.
_L = [(0, 0, 0), (6, 0, 0), (6, 2, 0), (2, 2, 0), (2, 6, 0), (0, 6, 0)]
_L_FACES = [(1, 3, 2), (1, 4, 3), (1, 6, 4), (4, 6, 5), (7, 8, 9), (7, 9, 10), (7, 10, 12), (10, 11, 12),
            (1, 2, 8), (1, 8, 7), (2, 3, 9), (2, 9, 8), (3, 4, 10), (3, 10, 9), (4, 5, 11), (4, 11, 10),
            (5, 6, 12), (5, 12, 11), (6, 1, 7), (6, 7, 12)]
#: a multi-object V-HACD output (10 convex pieces) whose face lines end in a space.
HOUSEHOLD_PIECES = HOUSEHOLD_DIR / "pile_train" / "toy_poisson_001_collision.obj"
#: pieces that share vertex positions: their union has edges with four faces.
TOUCHING_PIECES = HOUSEHOLD_DIR / "pile_train" / "CatLying_800_tex_collision.obj"


def write_l_shape(path, size=0.01, trailing=""):
    verts = [(x * size, y * size, z) for z in (0.0, 0.03) for x, y, _ in _L]
    text = "".join(f"v {x} {y} {z}\n" for x, y, z in verts)
    text += "".join(f"f {a} {b} {c}{trailing}\n" for a, b, c in _L_FACES)
    path.write_text(text)


def write_box(path, size=(0.05, 0.04, 0.03)):
    import open3d as o3d

    o3d.io.write_triangle_mesh(str(path), o3d.geometry.TriangleMesh.create_box(*size).compute_triangle_normals())


@pytest.fixture()
def folder(tmp_path, monkeypatch):
    monkeypatch.setenv("EQUIGQ_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv(FAULT_ENV, raising=False)
    monkeypatch.delenv("EQUIGQ_VHACD_TIMEOUT", raising=False)
    d = tmp_path / "meshes"
    d.mkdir()
    return d


def test_a_crash_in_the_vhacd_child_skips_that_mesh_and_loads_the_rest(folder, monkeypatch, caplog):
    write_box(folder / "box.obj")
    write_l_shape(folder / "l_shape.obj")
    write_l_shape(folder / "crashes.obj", size=0.012)
    # Fault injection: the child for crashes.obj kills itself with SIGSEGV, as V-HACD does on bad input.
    monkeypatch.setenv(FAULT_ENV, "segv:crashes.obj")
    with caplog.at_level(logging.WARNING, logger="sim.objects"):
        s = MeshFolderSet(folder)
    assert s.ids() == ["meshes/box", "meshes/l_shape"]
    reason = s.skipped["meshes/crashes"]
    assert "V-HACD crashed" in reason and "SIGSEGV" in reason and "139" in reason and "crashes.obj" in reason
    assert any("crashes.obj" in r.getMessage() for r in caplog.records)
    assert s.collision == {"meshes/box": "as is", "meshes/l_shape": "vhacd"}
    info = s.info("meshes/l_shape")
    assert info.extents == pytest.approx((0.03, 0.06, 0.06), abs=0.003)
    with World() as w:
        lo, hi = w.load_urdf(info.urdf).aabb()
        assert np.all(hi - lo > 0.02)


def test_a_hanging_vhacd_child_is_stopped_at_the_timeout(folder, monkeypatch):
    write_l_shape(folder / "hangs.obj")
    write_box(folder / "box.obj")
    monkeypatch.setenv(FAULT_ENV, "hang:hangs.obj")
    t0 = time.monotonic()
    s = MeshFolderSet(folder, vhacd_timeout=1.0)
    assert time.monotonic() - t0 < 8
    assert s.ids() == ["meshes/box"] and "timeout" in s.skipped["meshes/hangs"]


def test_a_mesh_that_really_crashes_vhacd_is_contained_and_rewritten_for_it(folder, tmp_path):
    # PyBullet's V-HACD segfaults reading face lines that end in a space (as in every household
    # collision mesh); run on the file as it is, the child dies and the caller gets a ValueError.
    raw = tmp_path / "trailing_space_l.obj"
    write_l_shape(raw, trailing=" ")
    try:
        run_vhacd(raw, tmp_path / "out.obj", timeout=60)
    except ValueError as e:
        assert "SIGSEGV" in str(e)
    else:
        pytest.skip("this PyBullet's V-HACD no longer crashes on trailing spaces")
    # The mesh folder hands V-HACD a plain rewrite instead, so the same file is decomposed.
    shutil.copy(raw, folder / "l_shape.obj")
    s = MeshFolderSet(folder)
    assert s.ids() == ["meshes/l_shape"] and s.collision["meshes/l_shape"] == "vhacd"


def test_convex_pieces_are_taken_as_they_are_without_vhacd(folder, tmp_path, monkeypatch):
    assert is_convex_pieces(HOUSEHOLD_PIECES) and is_convex_pieces(TOUCHING_PIECES)
    shutil.copy(HOUSEHOLD_PIECES, folder / "pieces.obj")
    shutil.copy(TOUCHING_PIECES, folder / "touching.obj")
    write_box(folder / "box.stl")
    # Any V-HACD run would now crash, so loading proves none ran.
    monkeypatch.setenv(FAULT_ENV, "segv:pieces.obj")
    s = MeshFolderSet(folder)
    assert s.ids() == ["meshes/box", "meshes/pieces", "meshes/touching"] and not s.skipped
    assert set(s.collision.values()) == {"as is"}
    assert not (tmp_path / "cache" / "vhacd").exists()
    info = s.info("meshes/pieces")
    with World() as w:
        lo, hi = w.load_urdf(info.urdf).aabb()
        # Bullet pads each convex hull's AABB by its collision margin, a few mm a side
        assert np.sort(hi - lo) == pytest.approx(info.extents, abs=0.01)


def test_non_convex_pieces_are_told_apart(tmp_path):
    write_l_shape(tmp_path / "l.obj")
    assert not is_convex_pieces(tmp_path / "l.obj")
    # one convex piece followed by a non-convex one: the whole mesh goes to V-HACD
    box = tmp_path / "box.obj"
    write_box(box)
    v_box = [ln for ln in box.read_text().splitlines() if ln.startswith("v ")]
    f_box = [ln for ln in box.read_text().splitlines() if ln.startswith("f ")]
    l_lines = (tmp_path / "l.obj").read_text().splitlines()
    shifted = [f"f {' '.join(str(int(t.split('/')[0]) + len(v_box)) for t in ln.split()[1:])}"
               if ln.startswith("f ") else ln for ln in l_lines]
    (tmp_path / "two.obj").write_text("\n".join(["o a", *v_box, *f_box, "o b", *shifted]) + "\n")
    assert not is_convex_pieces(tmp_path / "two.obj")
    with pytest.raises(ValueError, match="rtol"):
        is_convex_pieces(box, rtol=1.5)


def test_a_urdf_in_a_mesh_folder_is_used_as_it_is(folder, tmp_path, monkeypatch):
    src = HOUSEHOLD_DIR / "pile_train"
    for f in ("toy_poisson_001.urdf", "toy_poisson_001_visual.obj", "toy_poisson_001_collision.obj"):
        shutil.copy(src / f, folder / f)
    (folder / "broken.urdf").write_text('<robot><link><collision><geometry><mesh filename="gone.obj"/>'
                                        "</geometry></collision></link></robot>")
    monkeypatch.setenv(FAULT_ENV, "segv:toy_poisson_001_collision.obj")
    s = MeshFolderSet(folder)
    # its meshes are not objects of their own, and nothing was decomposed
    assert s.ids() == ["meshes/toy_poisson_001"] and s.collision["meshes/toy_poisson_001"] == "urdf"
    assert "missing" in s.skipped["meshes/broken"]
    assert not (tmp_path / "cache" / "vhacd").exists()


def test_bad_settings_are_value_errors_naming_them(folder, monkeypatch):
    with pytest.raises(ValueError, match="vhacd_timeout"):
        MeshFolderSet(folder, vhacd_timeout=0)
    monkeypatch.setenv("EQUIGQ_VHACD_TIMEOUT", "soon")
    with pytest.raises(ValueError, match="EQUIGQ_VHACD_TIMEOUT"):
        MeshFolderSet(folder)
    monkeypatch.delenv("EQUIGQ_VHACD_TIMEOUT")
    write_l_shape(folder / "l.obj")
    monkeypatch.setenv(FAULT_ENV, "explode")
    s = MeshFolderSet(folder)  # a malformed hook is a reason too, never a silent V-HACD run
    assert FAULT_ENV in s.skipped["meshes/l"]
