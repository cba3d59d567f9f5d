"""The shard -> batch bridge: shared crops per object, the paper's augmentation bounds,
deterministic batches, every grasp once per epoch, the on-disk cloud cache."""
from __future__ import annotations

import numpy as np

from sim.trainset import GraspTrainSet, scene_cloud


def _src(toy_data, cache_dir, **kw):
    kw = {"grasps_per_crop": 16, "crops_per_batch": 4, "cache_dir": cache_dir, **kw}
    return GraspTrainSet(toy_data, 64, 0.1, **kw)


def test_every_grasp_once_per_epoch_and_groups_share_their_object(toy_data, cache_dir):
    src = _src(toy_data, cache_dir, seed=1)
    for epoch in (0, 1):
        ids = np.concatenate([src.batch(epoch, i).grasp_id for i in range(src.n_batches())])
        assert sorted(ids.tolist()) == list(range(len(src.q)))
    b = src.batch(0, 0)
    assert b.points.shape == (4, 64, 3) and len(b.crop_index) == len(b.R) == len(b.q)
    for k in range(len(b.points)):
        rows = b.grasp_id[b.crop_index == k]
        assert 1 <= len(rows) <= 16
        assert len({(int(src.scene_of[r]), int(src.instance_of[r])) for r in rows}) == 1  # one object per crop


def test_augmentation_stays_within_the_paper_bounds(toy_data, cache_dir):
    src = _src(toy_data, cache_dir, seed=2)
    centroid = {(o.scene, o.instance): o.centroid for o in src.objects}
    offsets = []
    for i in range(src.n_batches()):
        b = src.batch(0, i)
        for j, r in enumerate(b.grasp_id):
            # t_rel = t - (perturbed centre - Gaussian shift): the offset from the centroid is the noise
            offsets.append(src.t[r] - b.t_rel[j] - centroid[(int(src.scene_of[r]), int(src.instance_of[r]))])
    offsets = np.asarray(offsets)
    assert np.abs(offsets).max() <= 0.02 + 5 * 0.005
    assert offsets.std() > 0.005  # uniform 2 cm noise is really applied
    a, b = src.batch(1, 0), src.batch(1, 0)
    np.testing.assert_array_equal(a.points, b.points)  # (seed, epoch, batch) fixes the batch
    assert not np.array_equal(src.batch(0, 0).grasp_id, src.batch(1, 0).grasp_id)  # reshuffled per epoch


def test_validation_mode_is_deterministic_centroid_crops(toy_data, cache_dir):
    src = _src(toy_data, cache_dir, augment=False, grasps_per_crop=1000)
    assert src.n_batches() == -(-len(src.objects) // 4)
    b0, b1 = src.batch(0, 0), src.batch(3, 0)
    np.testing.assert_array_equal(b0.points, b1.points)
    o = src.objects[0]
    rows = b0.grasp_id[b0.crop_index == 0]
    np.testing.assert_allclose(b0.t_rel[b0.crop_index == 0], src.t[rows] - o.centroid.astype(np.float32), atol=1e-6)


def test_clouds_are_cached_and_identical_to_a_fresh_render(toy_data, cache_dir):
    src = _src(toy_data, cache_dir)
    s = next(iter(src.clouds))
    cached = scene_cloud(src.specs[s], cache_dir)
    fresh = scene_cloud(src.specs[s], None)
    np.testing.assert_array_equal(cached[0], fresh[0])
    np.testing.assert_array_equal(cached[1], fresh[1])
    assert list((cache_dir / "clouds").glob("*.npz"))
    d = src.describe()
    assert d["n_grasps"] == src.n_grasps == len(src.q) and d["dropped_occluded"] == 0
    sub = _src(toy_data, cache_dir, max_grasps=60)
    assert 60 <= sub.n_grasps < src.n_grasps


def test_stored_scenes_can_be_seen_with_another_camera(toy_data, cache_dir):
    from sim.world import CameraSpec

    src = _src(toy_data, cache_dir)
    s = next(iter(src.clouds))
    low = CameraSpec(width=320, height=240)
    pts, lab = scene_cloud(src.specs[s], cache_dir, sensor=low)
    assert 0 < len(pts) < 0.3 * len(src.clouds[s][0])  # a quarter of the pixels, same pose and box
    assert set(np.unique(lab)) <= set(np.unique(src.clouds[s][1]))
    other = _src(toy_data, cache_dir, sensor=low)
    assert other.describe()["sensor"] == low.sensor_dict()
    np.testing.assert_array_equal(other.clouds[s][0], pts)


def test_a_one_folder_list_reads_exactly_as_the_folder(toy_data, cache_dir):
    one = _src(toy_data, cache_dir, seed=3)
    listed = GraspTrainSet([toy_data], 64, 0.1, grasps_per_crop=16, crops_per_batch=4, cache_dir=cache_dir, seed=3)
    assert listed.data_dirs == [toy_data] and listed.describe() == one.describe()
    for i in range(one.n_batches()):
        a, b = one.batch(1, i), listed.batch(1, i)
        for f in ("points", "crop_index", "R", "t_rel", "q", "c", "grasp_id"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


def test_several_folders_concatenate_with_their_scenes_kept_apart(toy_data, cache_dir, tmp_path):
    import pytest

    from tests.train.conftest import make_toy_dataset

    other = tmp_path / "other"
    other.mkdir()
    make_toy_dataset(other, cache_dir, seeds=(13,))
    a, b = _src(toy_data, cache_dir), _src(other, cache_dir)
    both = GraspTrainSet([toy_data, other], 64, 0.1, grasps_per_crop=16, crops_per_batch=4, cache_dir=cache_dir)
    assert both.n_grasps == a.n_grasps + b.n_grasps and len(both.q) == len(a.q) + len(b.q)
    # toy scenes 0, 1 then the other folder's scene 0 as scene 2, with its own cloud
    assert both.scene_offsets == [0, 2] and sorted(both.clouds) == [0, 1, 2]
    np.testing.assert_array_equal(both.clouds[2][0], b.clouds[0][0])
    np.testing.assert_array_equal(both.q, np.concatenate([a.q, b.q]))
    ids = np.concatenate([both.batch(0, i).grasp_id for i in range(both.n_batches())])
    assert sorted(ids.tolist()) == list(range(both.n_grasps))
    desc = both.describe()
    assert desc["folder"] == [str(toy_data), str(other)] and desc["n_grasps_in_folder"] == len(both.q)
    assert [f["n_grasps_in_folder"] for f in desc["folders"]] == [len(a.q), len(b.q)]
    with pytest.raises(ValueError, match="^data_dir: a folder is given twice"):
        GraspTrainSet([toy_data, toy_data], 64, cache_dir=cache_dir)
    val = tmp_path / "val"
    val.mkdir()
    make_toy_dataset(val, cache_dir, seeds=(14,), split="val")
    with pytest.raises(ValueError, match="^data_dir: folders of different object splits"):
        GraspTrainSet([toy_data, val], 64, cache_dir=cache_dir)


def test_a_repeated_folder_appears_that_many_times_per_epoch_and_repeat_one_changes_nothing(toy_data, cache_dir,
                                                                                             tmp_path):
    from collections import Counter

    import pytest

    from tests.train.conftest import make_toy_dataset

    other = tmp_path / "other"
    other.mkdir()
    make_toy_dataset(other, cache_dir, seeds=(13,))
    kw = {"grasps_per_crop": 16, "crops_per_batch": 4, "cache_dir": cache_dir, "seed": 3}
    plain = GraspTrainSet([toy_data, other], 64, 0.1, **kw)
    ones = GraspTrainSet([toy_data, other], 64, 0.1, repeat=[1, 1], **kw)
    assert ones.n_batches() == plain.n_batches() and ones.epoch_grasps == plain.n_grasps
    for i in range(plain.n_batches()):  # bit for bit the batches of the code before
        np.testing.assert_array_equal(ones.batch(1, i).grasp_id, plain.batch(1, i).grasp_id)
        np.testing.assert_array_equal(ones.batch(1, i).points, plain.batch(1, i).points)
    rep = GraspTrainSet([toy_data, other], 64, 0.1, repeat=[1, 3], **kw)
    n_toy = int((rep.scene_of < rep.scene_offsets[1]).sum())
    assert rep.n_grasps == plain.n_grasps and rep.epoch_grasps == n_toy + 3 * (rep.n_grasps - n_toy)
    for epoch in (0, 1):
        seen = Counter(np.concatenate([rep.batch(epoch, i).grasp_id for i in range(rep.n_batches())]).tolist())
        assert sum(seen.values()) == rep.epoch_grasps
        assert {seen[g] for g in range(n_toy)} == {1} and {seen[g] for g in range(n_toy, rep.n_grasps)} == {3}
    assert rep.describe()["repeat"] == [1, 3] and "repeat" not in plain.describe()
    with pytest.raises(ValueError, match="^repeat: expected one count per folder"):
        GraspTrainSet([toy_data, other], 64, 0.1, repeat=[2], **kw)
    with pytest.raises(ValueError, match="^repeat: expected integers >= 1"):
        GraspTrainSet([toy_data, other], 64, 0.1, repeat=[1, 0], **kw)
    with pytest.raises(ValueError, match="^repeat: evaluation batches"):
        GraspTrainSet([toy_data, other], 64, 0.1, repeat=[1, 2], augment=False, **kw)


def test_table_admissible_keeps_the_grasps_whose_hand_clears_the_table(toy_data, cache_dir):
    from planners import hand
    from sim.trainset import table_admissible_mask

    full = _src(toy_data, cache_dir)
    kept = _src(toy_data, cache_dir, table_admissible=True)
    ids = np.concatenate([o.grasps for o in kept.objects])
    assert 0 < len(ids) < full.n_grasps == len(full.q)
    # the lowest swept hand corner of every kept grasp is >= 5 mm above z = 0, of every other one below
    corners = np.concatenate([hand.box_corners(a, b) for a, b in hand.swept_boxes()])
    low = (full.t[:, None, 2] + np.einsum("mij,cj->mci", full.R.astype(np.float64), corners)[..., 2]).min(1)
    assert np.all(low[ids] >= 0.005 - 1e-6)
    others = np.setdiff1d(np.arange(len(full.q)), ids)
    assert np.all(low[others] < 0.005 + 1e-6)
    np.testing.assert_array_equal(table_admissible_mask(full.R, full.t), low >= 0.005)
