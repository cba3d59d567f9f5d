import pytest
import torch

from bench.mix_contributions import mix_contributions
from model.layers import MixConv


def _mix(d_point=3):
    torch.manual_seed(0)
    m = MixConv([6, 9], d_action=3, widths=(4, 5), d_point=d_point).eval()
    x = torch.randn(7, 11, 15 + d_point)
    a = torch.randn(7, 3)
    return m, x, a


def test_a_zero_started_block_adds_nothing_until_trained():
    m, x, a = _mix()
    c = mix_contributions(m, x, a)
    assert c["points"] == 0.0
    assert c["features"] > 0.1 and c["action"] > 0.1
    with torch.no_grad():
        m.W_p.fill_(0.5)
    c2 = mix_contributions(m, x, a)
    assert c2["points"] > 0.1
    assert c2["features"] == pytest.approx(c["features"])


def test_each_block_measured_alone():
    m, x, a = _mix()
    with torch.no_grad():
        for w in m.W_x:
            w.zero_()
    c = mix_contributions(m, x, a)
    assert c["features"] == 0.0 and c["action"] > 0.1
    x2 = x.clone()
    x2[..., :15] *= 2.0  # the features' term scales with them; the others do not move
    with torch.no_grad():
        for w in m.W_x:
            w.fill_(0.1)
    c1, c2 = mix_contributions(m, x, a), mix_contributions(m, x2, a)
    assert c2["features"] == pytest.approx(2 * c1["features"], rel=1e-5)
    assert c2["action"] == pytest.approx(c1["action"])


def test_wrong_width_names_x():
    m, x, a = _mix()
    with pytest.raises(ValueError, match="x: expected 18"):
        mix_contributions(m, x[..., :-1], a)
