import numpy as np
import pytest

from model import GraspEvaluator
from model.config import CONFIGS, get_config
from model.crop import make_crops
from model.pose import random_rotations


@pytest.fixture(scope="module")
def ev():
    return GraspEvaluator.load(config="equigqnet", random_init=True)


@pytest.fixture(scope="module")
def enc(ev):
    from tests.model.conftest import shape_cloud

    return ev.encode(shape_cloud(6000, np.random.default_rng(1)), [[0, 0, 0], [0.03, 0, 0]])


def _poses(m, seed=0):
    rng = np.random.default_rng(seed)
    return random_rotations(m, rng), rng.normal(scale=0.03, size=(m, 3))


@pytest.fixture(scope="module")
def served():
    """The shape the service runs (MODEL_CARD.md: 512 points per crop, MAF pooled over 64)."""
    from tests.model.conftest import shape_cloud

    sev = GraspEvaluator.load(config=get_config("equigqnet", n_points=512, pool_k=64), random_init=True)
    return sev, sev.encode(shape_cloud(6000, np.random.default_rng(1)), [[0, 0, 0], [0.03, 0, 0]])


# 10,000 poses (the service's limit) on the served shape in fp32; bf16 on 100 poses of the paper's
# shape, 13 scoring chunks of 8. On a CPU without native bf16 (AVX2 only) bf16 is emulated, and
# 10,000 bf16 poses of the paper's shape alone took 389 s of the suite.
@pytest.mark.parametrize("m, precision, shape", [(1, "fp32", "paper"), (100, "fp32", "paper"),
                                                 (100, "bf16", "paper"), (10_000, "fp32", "served")])
def test_shapes_dtypes_and_ranges(ev, enc, served, m, precision, shape):
    """Batch sizes 1 to 10,000, fp32 and bf16 (as a CPU deployment with native bf16 runs it)."""
    ev, enc = (ev, enc) if shape == "paper" else served
    ev.precision = precision
    try:
        R, t = _poses(m)
        out = ev.score(enc, R, t)
        for a in (out.quality, out.collision, out.score):
            assert a.shape == (m,) and a.dtype == np.float32
            assert np.all((a >= 0) & (a <= 1))
        np.testing.assert_allclose(out.score, out.quality * (1 - out.collision), rtol=1e-6)
        if m > 1:  # chunking must not change results: the first 7 scored alone match
            head = ev.score(enc, R[:7], t[:7])
            np.testing.assert_allclose(head.logits, out.logits[:7], atol=1e-5 if precision == "fp32" else 2e-2)
    finally:
        ev.precision = "fp32"


def test_encoded_crops_describe_themselves(ev, enc):
    assert len(enc) == 2 and enc.points.shape == (2, 1024, 3) and enc.centers.dtype == np.float32
    assert np.all(enc.n_raw > 1024) and enc.nbytes > enc.points.nbytes
    assert np.linalg.norm(enc.points, axis=-1).max() <= ev.crop_radius + 1e-6


def test_nearest_crop_default(ev, enc):
    R, t = _poses(4, 1)
    t = enc.centers[[1, 0, 1, 1]] + 0.001
    np.testing.assert_array_equal(ev.score(enc, R, t).logits, ev.score(enc, R, t, crop=[1, 0, 1, 1]).logits)


def test_score_many_matches_separate_calls(ev, enc):
    enc2 = ev.encode(enc.points[0] + 0.5, [[0.5, 0.5, 0.5]])
    (R1, t1), (R2, t2) = _poses(3, 2), _poses(5, 3)
    a, b = ev.score_many([(enc, R1, t1, None), (enc2, R2, t2 + 0.5, 0)])
    np.testing.assert_allclose(a.logits, ev.score(enc, R1, t1).logits, atol=1e-5)
    np.testing.assert_allclose(b.logits, ev.score(enc2, R2, t2 + 0.5, 0).logits, atol=1e-5)


def test_encode_is_deterministic_and_orientation_independent(enc, ev):
    from tests.model.conftest import shape_cloud

    pts = shape_cloud(6000, np.random.default_rng(1))
    a, _, n = make_crops(pts, [[0, 0, 0]], 0.1, 1024)
    b, _, _ = make_crops(pts, [[0, 0, 0]], 0.1, 1024)
    np.testing.assert_array_equal(a, b)
    R0 = random_rotations(1, np.random.default_rng(9))[0]
    c, _, _ = make_crops(pts @ R0.T, [[0, 0, 0]], 0.1, 1024)
    np.testing.assert_allclose(c, a @ R0.T, atol=1e-6)  # the same points are chosen, rotated
    small, _, n_small = make_crops(pts[:300], [[0, 0, 0]], 0.1, 1024)  # fewer than 1024: keep all + draw
    assert n_small[0] == 300 and small.shape == (1, 1024, 3)
    assert len(np.unique(small[0], axis=0)) == 300


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda ev, enc: ev.encode(np.full((10, 3), np.nan), [[0, 0, 0]]), "points"),
        (lambda ev, enc: ev.encode(np.zeros((10, 2)), [[0, 0, 0]]), "points"),
        (lambda ev, enc: ev.encode(np.zeros((10, 3)), [[1.0, 1.0, 1.0]]), "centers[0]"),
        (lambda ev, enc: ev.encode(np.zeros((10, 3)), np.zeros((0, 3))), "centers"),
        (lambda ev, enc: ev.score(enc, np.eye(3)[None] * 1.1, np.zeros((1, 3))), "rotations[0]"),
        (lambda ev, enc: ev.score(enc, np.diag([1.0, 1.0, -1.0])[None], np.zeros((1, 3))), "rotations[0]"),
        (lambda ev, enc: ev.score(enc, np.eye(3)[None], np.zeros((2, 3))), "translations"),
        (lambda ev, enc: ev.score(enc, np.eye(3)[None], np.full((1, 3), np.inf)), "translations"),
        (lambda ev, enc: ev.score(enc, np.full((1, 3, 3), np.nan), np.zeros((1, 3))), "rotations"),
        (lambda ev, enc: ev.score(enc, np.eye(3)[None], np.zeros((1, 3)), crop=5), "crop[0]"),
        (lambda ev, enc: ev.score(enc, np.eye(3)[None], np.zeros((1, 3)), crop=[0, 1]), "crop"),
        (lambda ev, enc: ev.score("not encoded", np.eye(3)[None], np.zeros((1, 3))), "enc"),
        (lambda ev, enc: GraspEvaluator.load(config="no_such_model"), "config"),
        (lambda ev, enc: GraspEvaluator.load(config="equigqnet", precision="fp8"), "precision"),
    ],
)
def test_bad_input_raises_a_clear_value_error(ev, enc, call, field):
    with pytest.raises(ValueError) as e:
        call(ev, enc)
    assert str(e.value).startswith(field), str(e.value)


def test_scores_from_another_model_are_refused(ev, enc):
    other = GraspEvaluator.load(config="graspgen", random_init=True)
    with pytest.raises(ValueError, match="^enc: encoded by model"):
        other.score(enc, np.eye(3)[None], np.zeros((1, 3)))


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_every_config_builds_and_scores(name):
    cfg = get_config(name, n_points=128, k=8)
    ev = GraspEvaluator.load(config=cfg, random_init=True)
    rng = np.random.default_rng(0)
    enc = ev.encode(rng.normal(scale=0.03, size=(500, 3)), [[0, 0, 0]])
    R, t = _poses(3)
    out = ev.score(enc, R, t)
    assert out.score.shape == (3,) and np.all(np.isfinite(out.logits))
    assert bool(enc.features) == cfg.shared_encoding


def test_checkpoint_roundtrip_gives_identical_scores(tmp_path, ev, enc):
    path = ev.save(tmp_path / "ckpt.pt", note="test")
    ev2 = GraspEvaluator.load(path)
    assert ev2.name == ev.name and not ev2.is_random_init and len(ev2.weights_id) == 12
    R, t = _poses(16, 7)
    enc2 = ev2.encode(enc.points[0] + enc.centers[0], enc.centers)
    np.testing.assert_array_equal(ev.score(enc, R, t).logits, ev2.score(enc2, R, t).logits)


def test_bf16_autocast_tracks_fp32(enc):
    ev32 = GraspEvaluator.load(config="equigqnet", random_init=True, seed=3)
    ev16 = GraspEvaluator.load(config="equigqnet", random_init=True, seed=3, precision="bf16")
    pts = enc.points[0] + enc.centers[0]
    R, t = _poses(64, 8)
    a = ev32.score(ev32.encode(pts, enc.centers), R, t)
    b = ev16.score(ev16.encode(pts, enc.centers), R, t)
    assert np.abs(a.quality - b.quality).max() < 0.02


def test_support_band_leaves_the_table_out_of_the_crop():
    from tests.model.conftest import shape_cloud

    rng = np.random.default_rng(3)
    obj = shape_cloud(3000, rng) + np.float32([0, 0, 0.04])  # standing on z = 0
    table = np.c_[rng.uniform(-0.15, 0.15, (6000, 2)), np.zeros(6000)].astype(np.float32)
    pts = np.vstack([obj, table])
    centre = [[0.0, 0.0, 0.04]]
    plane = [0.0, 0.0, 1.0, 0.0]
    kept, _, n_kept = make_crops(pts, centre, 0.1, 512)
    assert np.mean(kept[0, :, 2] + 0.04 < 1e-6) > 0.3  # FPS on the whole crop: much of it is table
    lifted, _, n_lifted = make_crops(pts, centre, 0.1, 512, plane=plane, support_band=0.01)
    assert lifted[0, :, 2].min() + 0.04 >= 0.01 - 1e-6 and n_lifted[0] < n_kept[0]
    # no plane, or a zero band: the paper's crop, point for point
    np.testing.assert_array_equal(make_crops(pts, centre, 0.1, 512, support_band=0.01)[0], kept)
    np.testing.assert_array_equal(make_crops(pts, centre, 0.1, 512, plane=plane)[0], kept)
    # a crop holding nothing above the band keeps the table rather than failing
    flat, _, n_flat = make_crops(table, [[0.0, 0.0, 0.0]], 0.1, 512, plane=plane, support_band=0.01)
    assert n_flat[0] > 0 and np.allclose(flat[0, :, 2], 0.0)
    with pytest.raises(ValueError, match="plane"):
        make_crops(pts, centre, 0.1, 512, plane=[0, 0, 2, 0], support_band=0.01)
    with pytest.raises(ValueError, match="support_band"):
        get_config("equigqnet", support_band=-0.01)


def test_an_evaluator_with_a_support_band_encodes_without_the_table():
    from tests.model.conftest import shape_cloud

    rng = np.random.default_rng(4)
    obj = shape_cloud(3000, rng) + np.float32([0, 0, 0.04])
    table = np.c_[rng.uniform(-0.15, 0.15, (6000, 2)), np.zeros(6000)].astype(np.float32)
    ev = GraspEvaluator.load(config=get_config("equigqnet", n_points=256, support_band=0.01))
    with_table = ev.encode(np.vstack([obj, table]), [[0.0, 0.0, 0.04]], plane=[0, 0, 1, 0])
    without = ev.encode(obj[obj[:, 2] >= 0.01], [[0.0, 0.0, 0.04]])
    np.testing.assert_array_equal(with_table.points, without.points)
    R, t = random_rotations(8, rng), np.zeros((8, 3)) + [0, 0, 0.04]
    np.testing.assert_allclose(ev.score(with_table, R, t).logits, ev.score(without, R, t).logits, atol=1e-6)
