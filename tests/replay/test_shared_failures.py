"""``bench.shared_failures``: the observed top of each object in a labelled cloud, and its bins."""
from __future__ import annotations

import numpy as np
import pytest

from bench.shared_failures import TOP_BINS, observed_tops, top_bin


def test_observed_tops_take_each_labels_highest_point_and_leave_the_table_out():
    pts = np.array([[0, 0, 0.0], [0.1, 0, 0.5], [0, 0, 0.012], [0, 0.1, 0.019], [0, 0, 0.061]])
    lab = np.array([-1, -1, 0, 0, 3])
    assert observed_tops(pts, lab) == {0: pytest.approx(0.019), 3: pytest.approx(0.061)}
    with pytest.raises(ValueError, match="points, labels"):
        observed_tops(pts[:, :2], lab)
    with pytest.raises(ValueError, match="points, labels"):
        observed_tops(pts, lab[:-1])


def test_top_bins_split_flat_low_and_the_rest_at_their_edges():
    assert TOP_BINS[:3] == (0.0, 0.025, 0.04)
    assert top_bin(0.0) == "< 25 mm" and top_bin(0.0249) == "< 25 mm"
    assert top_bin(0.025) == "25-40 mm" and top_bin(0.0399) == "25-40 mm"
    assert top_bin(0.04) == ">= 40 mm" and top_bin(0.3) == ">= 40 mm"
    with pytest.raises(ValueError, match="top"):
        top_bin(float("nan"))
    with pytest.raises(ValueError, match="outside the bins"):
        top_bin(-0.001)
