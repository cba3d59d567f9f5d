"""Object sets: fixed disjoint splits, the paper's scaling rule, mesh folders with bad meshes skipped."""
from __future__ import annotations

import numpy as np
import pytest

from sim.objects import MeshFolderSet, load_object_set, paper_scale
from sim.world import World


def test_pybullet_splits_are_fixed_and_disjoint():
    s = load_object_set("pybullet")
    tr, va, te = (set(s.ids(k)) for k in ("train", "val", "test"))
    assert not (tr & va) and not (tr & te) and not (va & te)
    assert "random_urdfs/000" in tr and "random_urdfs/699" in tr and "random_urdfs/700" in va
    assert "random_urdfs/850" in te and "duck" in te
    assert (len(tr), len(va)) == (700, 150)
    # the one shipped mesh with only NaN vertices is skipped with its reason, not crashed on
    assert "random_urdfs/168" not in s.usable_ids("train")
    assert "no finite vertices" in s.skipped["random_urdfs/168"]
    with pytest.raises(ValueError, match="split"):
        s.ids("training")


def test_paper_scale_rule():
    rng = np.random.default_rng(0)
    scales = [paper_scale(0.2, rng) for _ in range(200)]
    mids = 0.2 * np.array(scales)
    assert mids.min() >= 0.5 * 0.08 and mids.max() <= 0.8 * 0.08
    assert paper_scale(0.05, rng) == 1.0  # already fits the opening: untouched
    with pytest.raises(ValueError, match="middle_extent"):
        paper_scale(0.0, rng)
    info = load_object_set().info("soccerball")  # 1 m ball
    assert 0.04 <= info.extents[1] * info.scale <= 0.064


def test_mesh_folder_skips_bad_meshes_and_loads_good_ones(tmp_path, monkeypatch, caplog):
    import open3d as o3d

    monkeypatch.setenv("EQUIGQ_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "meshes"
    folder.mkdir()
    box = o3d.geometry.TriangleMesh.create_box(0.12, 0.03, 0.1)  # middle extent 0.1 > 0.08: gets scaled
    o3d.io.write_triangle_mesh(str(folder / "box.obj"), box)
    o3d.io.write_triangle_mesh(str(folder / "box_stl.stl"), o3d.geometry.TriangleMesh.create_box(0.05, 0.04, 0.03).compute_triangle_normals())
    (folder / "empty.obj").write_text("# nothing here\n")
    flat = o3d.geometry.TriangleMesh()
    flat.vertices = o3d.utility.Vector3dVector(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]))
    flat.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [1, 3, 2]]))
    o3d.io.write_triangle_mesh(str(folder / "flat.obj"), flat)
    s = MeshFolderSet(folder)
    assert sorted(s.ids()) == ["meshes/box", "meshes/box_stl"]
    assert "empty" in s.skipped["meshes/empty"] and "zero volume" in s.skipped["meshes/flat"]
    info = s.info("meshes/box")
    assert info.extents[1] == pytest.approx(0.1, abs=0.01)
    assert 0.04 <= info.extents[1] * info.scale <= 0.064
    assert s.info("meshes/box_stl").scale == 1.0
    with World() as w:
        b = w.load_urdf(info.urdf, scale=info.scale)
        lo, hi = b.aabb()
        assert np.all(hi - lo > 0.01)
