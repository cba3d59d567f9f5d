"""model.pose: the single-matrix quaternion path is the batched one, bit for bit."""
from __future__ import annotations

import numpy as np

from model.pose import matrix_to_quat, quat_to_matrix, rotation_to_quat


def test_rotation_to_quat_is_matrix_to_quat_bit_for_bit():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    # every Shepperd branch: random rotations plus the half-turns about each axis and the identity
    R = np.concatenate([quat_to_matrix(q), np.eye(3)[None], np.diag([1.0, -1, -1])[None],
                        np.diag([-1.0, 1, -1])[None], np.diag([-1.0, -1, 1])[None]])
    ref = matrix_to_quat(R)
    got = np.array([rotation_to_quat(r) for r in R])
    assert np.array_equal(got, ref)
    assert (got[:, 3] >= 0).all()
    # a nested list works as well as an array
    assert rotation_to_quat(R[7].tolist()) == ref[7].tolist()
