"""The household object set: it loads, splits by item (both sizes of an item together), keeps its
test items out of training and validation, and gets its masses from the protocol, not its URDFs."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from sim.objects import GRIPPER_OPENING, HOUSEHOLD_DIR, SPLITS, load_object_set
from sim.scene import ObjectSpec, SceneSpec, build_scene, generate_scene

DATA = Path(__file__).resolve().parents[2] / "data"


def test_household_set_loads_and_splits_by_item():
    s = load_object_set("household")
    ids = s.ids()
    assert len(ids) == 417 and len({s.item(i) for i in ids}) == 303
    packed = [i for i in ids if i.startswith("household/packed/")]
    assert len(packed) == 114
    ratio = []
    for i in packed:  # the larger copy of an item is in the pile set too, and in the same split
        twin = "household/pile/" + s.item(i)
        assert twin in ids and s.split_of(twin) == s.split_of(i)
        ratio.append(s.info(i).extents[1] / s.info(twin).extents[1])
    assert min(ratio) > 0.999 and 1.4 < np.median(ratio) < 1.6  # measured: 1.0 (6 items) to 2.7, median 1.5
    by = {k: set(s.ids(k)) for k in SPLITS}
    assert not (by["train"] & by["val"]) and not (by["train"] & by["test"]) and not (by["val"] & by["test"])
    assert set().union(*by.values()) == set(ids)
    # Fixed by a hash of the item name: these counts may only change if the objects do.
    assert {k: len({s.item(i) for i in v}) for k, v in by.items()} == {"train": 217, "val": 41, "test": 45}
    assert s.usable_ids() == ids and not s.skipped
    with pytest.raises(ValueError, match="object_id"):
        s.split_of("household/pile/not_an_item")


def test_household_objects_follow_the_paper_scaling_rule():
    s = load_object_set("household")
    infos = [s.info(i) for i in s.ids()]
    mid = np.array([o.extents[1] for o in infos])
    scale = np.array([o.scale for o in infos])
    assert np.all(scale[mid <= GRIPPER_OPENING] == 1.0)
    scaled = mid[scale < 1] * scale[scale < 1]
    assert len(scaled) > 10 and scaled.min() >= 0.5 * GRIPPER_OPENING and scaled.max() <= 0.8 * GRIPPER_OPENING


def test_no_test_object_enters_training_or_validation():
    for name in ("household", "mixed", "pybullet"):
        s = load_object_set(name)
        test, seen = set(s.ids("test")), set(s.ids("train")) | set(s.ids("val"))
        assert test and not (test & seen), name
    h = load_object_set("household")
    test_items = {h.item(i) for i in h.ids("test")}
    assert not test_items & {h.item(i) for i in h.ids("train") + h.ids("val")}
    m = load_object_set("mixed")
    assert {i for i in m.ids("test") if i.startswith("household/")} == set(h.ids("test"))
    # ... and no committed dataset holds an object outside the split it was generated for.
    for folder in ("train", "val"):
        man = json.loads((DATA / folder / "manifest.json").read_text())
        split, oset = man["config"]["split"], load_object_set(man["config"]["object_set"])
        assert split == folder
        ids = set()
        for e in man["shards"].values():
            with np.load(DATA / folder / e["file"]) as z:
                for spec in z["specs"]:
                    ids |= {o["object_id"] for o in json.loads(str(spec))["objects"]}
        assert ids and {oset.split_of(i) for i in ids} == {split}, folder


def test_mixed_set_is_pybullet_plus_household_with_their_splits_and_scales():
    m, p, h = (load_object_set(n) for n in ("mixed", "pybullet", "household"))
    assert set(m.ids()) == set(p.ids()) | set(h.ids())
    for i in ("random_urdfs/000", "random_urdfs/900", "duck", h.ids("val")[0], h.ids("test")[0]):
        part = h if i.startswith("household/") else p
        assert m.split_of(i) == part.split_of(i) and m.info(i).scale == part.info(i).scale
    assert "random_urdfs/168" not in m.usable_ids("train")  # the part's broken object stays skipped
    with pytest.raises(ValueError, match="object_id"):
        m.split_of("nope")


def test_household_masses_come_from_the_protocol_not_the_urdf():
    oid = "household/packed/Amicelli_800_tex"
    s = load_object_set("household")
    info = s.info(oid)
    urdf_mass = float(re.search(r'<mass value="([^"]+)"', Path(info.urdf).read_text()).group(1))
    expected = 1000.0 * info.volume * info.scale ** 3  # nominal density x collision volume
    assert abs(urdf_mass - expected) > 0.5 * expected  # the URDF's own mass would be far off
    spec = SceneSpec(0, "household", (ObjectSpec(oid, info.scale, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0, 1.0)),))
    scene = build_scene(spec)
    try:
        assert scene.bodies[0].dynamics()["mass"] == pytest.approx(expected, rel=1e-6)
    finally:
        scene.world.close()
    # dropped and settled like any object: it comes to rest on the table, inside the workspace
    spec = generate_scene(3, [oid], n_objects=1, object_set="household")
    (o,) = spec.objects
    assert 0.0 < o.position[2] < 0.1 and max(abs(o.position[0]), abs(o.position[1])) < 0.22


def test_household_folder_keeps_its_attribution():
    readme = (HOUSEHOLD_DIR / "README.md").read_text()
    assert "Edge-Grasp-Network" in readme and "MIT" in readme and "split by `<name>`" in readme
    assert "MIT License" in (HOUSEHOLD_DIR / "LICENSE.edge-grasp-network").read_text()


def test_household_collision_set_renders_what_the_fingers_hit(tmp_path, monkeypatch):
    """Same ids, splits and scales as ``household``; each body's visual shape is its collision mesh,
    and a pose whose physics is unchanged renders a silhouette at least as large (the convex pieces
    enclose the textured mesh)."""
    from sim.objects import HouseholdCollisionSet

    monkeypatch.setenv("EQUIGQ_CACHE", str(tmp_path))
    hh, hc = load_object_set("household"), HouseholdCollisionSet()
    assert hc.ids() == hh.ids() and hc.ids("test") == hh.ids("test")
    oid = "household/pile/jar_poisson_006"
    assert hc.info(oid).scale == hh.info(oid).scale and hc.info(oid).extents == hh.info(oid).extents
    col = re.search(r'<collision>.*?filename="([^"]+)"', Path(hh.info(oid).urdf).read_text(), re.S).group(1)
    derived = Path(hc.info(oid).urdf).read_text()
    assert derived.count(str((HOUSEHOLD_DIR / "pile_train" / col).resolve())) == 2
    assert HouseholdCollisionSet().info(oid).urdf == hc.info(oid).urdf  # written once, found again
    pixels = []
    for s in (hh, hc):
        spec = SceneSpec(0, "household", (ObjectSpec(oid, s.info(oid).scale, (0.0, 0.0, 0.06), (0.0, 0.0, 0.0, 1.0)),))
        scene = build_scene(spec, object_set=s)
        try:
            p, uid = scene.world.p, scene.bodies[0].uid
            shape = p.getVisualShapeData(uid)[0][4].decode()
            assert (Path(shape).name == col) == (s is hc)
            view = p.computeViewMatrix([0.3, 0.0, 0.3], [0.0, 0.0, 0.05], [0.0, 0.0, 1.0])
            proj = p.computeProjectionMatrixFOV(45, 1.0, 0.1, 2.0)
            seg = np.asarray(p.getCameraImage(160, 160, view, proj)[4]).reshape(160, 160)
            pixels.append(int((seg == uid).sum()))
            # the collision mesh's vertices, in the world, measured to what the camera renders
            import open3d as o3d

            m = o3d.io.read_triangle_mesh(str(HOUSEHOLD_DIR / "pile_train" / col))
            v = np.asarray(m.vertices)[np.asarray(m.triangles)].mean(1)  # face centres: where a hull bulges
            body = scene.bodies[0]
            T = body.pose
            far = body.visual_distance(v * s.info(oid).scale @ T.R.T + T.t).max()
            assert (far < 1e-4) if s is hc else (far > 0.003), far  # measured: 4.6 mm
        finally:
            scene.world.close()
    assert pixels[0] > 500 and pixels[1] > pixels[0]


def test_render_mismatch_is_bullets_floor_where_one_mesh_serves_both(tmp_path, monkeypatch):
    """Ray hits on the collision geometry lie within Bullet's ~2 mm ray-test floor of the rendered
    mesh when the URDF names one mesh for both (a random_urdfs object, a household-collision
    object); the jar's own collision pieces reach further out (measured: 7.3 mm at the most)."""
    from sim.objects import HouseholdCollisionSet, render_mismatch

    monkeypatch.setenv("EQUIGQ_CACHE", str(tmp_path))
    oid = "household/pile/jar_poisson_006"
    same = [render_mismatch(load_object_set("pybullet"), "random_urdfs/900"), render_mismatch(HouseholdCollisionSet(), oid)]
    for m in same:
        assert m["median"] <= m["p95"] <= m["max"] <= 0.0021, m
    own = render_mismatch(load_object_set("household"), oid)
    assert own["max"] > 0.004 and own["p95"] > max(m["p95"] for m in same), own
