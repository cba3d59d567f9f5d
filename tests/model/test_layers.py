import pytest
import torch

from model.layers import GVN, VNBatchNorm, VNLeakyReLU, VNLinear, VNLinearLeakyReLU
from model.encoder import EdgeConv, EquivariantEdgeConv
from tests.model.equivariance import assert_equivariant, equivariance_error

X = torch.randn(4, 64, 7, 3)  # (B, N, C, 3)


@pytest.mark.parametrize("layer", [VNLinear(7, 5), GVN(7, 5), VNBatchNorm(7), VNLeakyReLU(7), VNLinearLeakyReLU(7, 5)],
                         ids=lambda l: type(l).__name__)
@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
def test_vector_layers_are_so3_equivariant(layer, train):
    layer.train(train)
    assert_equivariant(layer, X)


def test_gvn_gate_is_a_real_nonlinearity():
    """GVN must not collapse to the linear map K = W_K V: the gate varies across channels/points."""
    gvn = GVN(7, 5).eval()
    with torch.no_grad():
        K = (X.transpose(-1, -2) @ gvn.W_KQ[:5].t()).transpose(-1, -2)
        g = gvn(X).norm(dim=-1) / K.norm(dim=-1)
    assert 0 < g.min() < g.max() < 1 and g.std() > 0.01


def test_equivariant_edgeconv_level():
    level = EquivariantEdgeConv(c_in=7, c_equiv=1, c_prop=10, k=8).eval()
    assert_equivariant(level, X)


def test_check_detects_a_non_equivariant_layer():
    """The helper can fail: a scalar DGCNN level on flattened coordinates is not equivariant."""
    level = EdgeConv(d_in=21, d_equiv=3, d_prop=30, k=8).eval()
    f = lambda V: level(V.flatten(-2))[0].unflatten(-1, (1, 3))  # noqa: E731
    assert equivariance_error(f, X) > 1e-2


@pytest.mark.parametrize("m", [0, 1, 19])  # 19: chunks of 8 plus a partial one
def test_max_projection_matches_dense_max_pool_and_its_gradient(m):
    """In float64 (no ties) the chunked forward and the argmax backward give the dense
    ``amax(x W^T)`` and autograd's gradients of it."""
    from model.fusion import max_projection

    g = torch.Generator().manual_seed(m)
    x0 = torch.randn(m, 37, 11, generator=g, dtype=torch.float64)
    W0 = torch.randn(23, 11, generator=g, dtype=torch.float64)
    w = torch.linspace(-1, 2, 23, dtype=torch.float64)
    out = {}
    for name, f in (("dense", lambda x, W: torch.matmul(x, W.t()).amax(dim=1)), ("fused", max_projection)):
        x, W = x0.clone().requires_grad_(), W0.clone().requires_grad_()
        y = f(x, W)
        (y * w).sum().backward()
        out[name] = (y.detach(), x.grad, W.grad)
    assert out["fused"][0].shape == (m, 23)
    for a, b in zip(out["dense"], out["fused"]):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    if m:
        # one point per channel receives that channel's gradient
        assert int((out["fused"][1].abs().sum(-1) > 0).sum()) <= m * 23
        with torch.no_grad():
            torch.testing.assert_close(max_projection(x0, W0), out["dense"][0])
