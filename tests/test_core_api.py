"""The FoP-ASM core's API: the functional markers and loss, the modules' options, errors and structure.

None of these depends on the block's execution path (``fopasm.impl``); the properties of the block's
outputs and gradients, on both paths, are in test_core.py.
"""

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given
from hypothesis import strategies as st
from test_core import randn, randomize, shapes

import fopasm
from fopasm import FoPASM, FoPASMError, ManifoldSubspace, SubspaceRegularization
from fopasm.functional import angular_marker, subspace_loss


@given(st.integers(1, 3), st.integers(1, 16), st.integers(1, 5), st.integers(0, 2**16))
def test_identical_views_give_zero_mean_and_tau_log_c(b, c, hw, seed):
    center = randn(seed, b, c, hw, hw)
    aux = center.unsqueeze(1).expand(b, 3, c, hw, hw)
    phi = angular_marker(center, aux, merge="cat", tau=0.07)
    torch.testing.assert_close(phi[:, :, 0], torch.zeros_like(phi[:, :, 0]))
    torch.testing.assert_close(phi[:, :, 1], torch.full_like(phi[:, :, 1], 0.07 * math.log(c)))


@given(shapes, st.integers(0, 2**16), st.floats(0.01, 2.0))
def test_lse_pool_bounds(shape, seed, tau):
    b, a, c, h, w = shape
    center, aux = randn(seed, b, c, h, w) * 5, randn(seed + 1, b, a, c, h, w) * 5
    phi = angular_marker(center, aux, merge="cat", tau=tau)
    mean, lse = phi[:, :, 0], phi[:, :, 1]
    dmax = (aux - center.unsqueeze(1)).amax(2)
    eps = 1e-9
    assert torch.all(dmax <= lse + eps) and torch.all(lse <= dmax + tau * math.log(c) + eps)
    assert torch.all(mean <= dmax + eps)


@given(shapes, st.integers(0, 2**16))
def test_loss_nonnegative_and_zero_for_exact_reconstruction(shape, seed):
    b, a, c, h, w = shape
    r = randn(seed, b, a + 1, c, h, w)
    assert subspace_loss(r, randn(seed + 1, *r.shape)) >= 0
    assert subspace_loss(r, r) == 0
    # A full-rank subspace with identity projections reconstructs r* exactly.
    sub = ManifoldSubspace(c, rank=c, dtype=torch.float64)
    with torch.no_grad():
        sub.down.weight.copy_(torch.eye(c).view(c, c, 1, 1)); sub.down.bias.zero_()
        sub.up.weight.copy_(torch.eye(c).view(c, c, 1, 1)); sub.up.bias.zero_()
    out = sub(r[:, 0], r[:, 1:], r[:, 1:])
    assert SubspaceRegularization()(out.r_star, out.r_proj) == 0


def test_regularization_weight_and_normalisation():
    r_star, r_proj = torch.ones(2, 3, 4, 5, 6), torch.zeros(2, 3, 4, 5, 6)
    r_proj[0, 0, 0, 0, 0] = 3.0  # (1 - 3)^2 = 4 instead of 1: adds 3 to the sum of squares
    n = r_star.numel()
    assert torch.isclose(SubspaceRegularization(weight=0.5)(r_star, r_proj), torch.tensor(0.5 * (n + 3) / n))


def test_gradcheck_angular_marker():
    center, aux = randn(0, 2, 5, 3, 2).requires_grad_(), randn(1, 2, 3, 5, 3, 2).requires_grad_()
    for merge in ("add", "cat"):
        assert torch.autograd.gradcheck(lambda c, a, merge=merge: angular_marker(c, a, merge=merge), (center, aux))


def test_state_dict_round_trip():
    a, b = randomize(FoPASM(32), 3).eval(), FoPASM(32).eval()
    b.load_state_dict(a.state_dict())
    x, y = torch.randn(1, 32, 6, 6), torch.randn(1, 2, 32, 6, 6)
    oa, ob = a(x, y), b(x, y)
    assert all(torch.equal(u, v) for u, v in zip(oa, ob))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16])
def test_pooling_stays_finite_for_large_differences(dtype):
    center = torch.zeros(1, 8, 3, 3, dtype=dtype)
    aux = torch.empty(1, 2, 8, 3, 3).uniform_(-1e4, 1e4).to(dtype)
    aux[0, 0, 0] = 1e4
    aux[0, 1] = -1e4
    phi = angular_marker(center, aux, merge="cat")
    assert torch.isfinite(phi).all()
    assert torch.allclose(phi[0, 0, 1].float(), torch.full((3, 3), 1e4), rtol=1e-2)


def test_ablation_options_change_structure():
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    full = FoPASM(64)
    assert n(FoPASM(64, marker=False)) == n(full) - n(full.marker)
    assert FoPASM(64, merge="cat").marker.proj.in_channels == 2
    assert FoPASM(64, merge="cat", lse_pool=False).marker.proj.in_channels == 1
    assert FoPASM(64, regularization=False)(torch.randn(1, 64, 2, 2), torch.randn(1, 1, 64, 2, 2)).reg_loss == 0
    no_mani = FoPASM(64, manifold=False)
    assert not hasattr(no_mani.subspace, "down") and no_mani.reg is None
    assert FoPASM(64, gamma_init=0.25).gamma.item() == 0.25
    assert FoPASM(64, rank=4).subspace.rank == 4 and FoPASM(64, hidden_dim=8).marker.hidden_dim == 8


@pytest.mark.parametrize(
    "center, aux, match",
    [
        (torch.randn(8, 4, 4), torch.randn(1, 2, 8, 4, 4), "center must be"),
        (torch.randn(1, 8, 4, 4), torch.randn(1, 8, 4, 4), "aux must be"),
        (torch.randn(1, 6, 4, 4), torch.randn(1, 2, 6, 4, 4), "channels=8"),
        (torch.randn(2, 8, 4, 4), torch.randn(1, 2, 8, 4, 4), "does not match center"),
        (torch.randn(1, 8, 4, 4), torch.randn(1, 2, 8, 4, 5), "does not match center"),
    ],
)
def test_shape_errors_name_the_argument(center, aux, match):
    with pytest.raises(FoPASMError, match=match):
        FoPASM(8)(center, aux)


def test_dtype_error():
    with pytest.raises(TypeError, match="floating point"):
        FoPASM(8)(torch.ones(1, 8, 2, 2, dtype=torch.long), torch.ones(1, 1, 8, 2, 2, dtype=torch.long))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(tau=0.0), "tau must be a number > 0"),
        (dict(tau=-1.0), "tau must be a number > 0"),
        (dict(merge="mul"), "merge must be"),
        (dict(mean_pool=False, lse_pool=False), "pooling"),
        (dict(marker_lowpass=4), "odd kernel"),
        (dict(residual_lowpass=-1), "odd kernel"),
        (dict(drop=1.0), "drop must be"),
        (dict(rank=0), "rank must be"),
        (dict(embed_dim=0), "embed_dim must be"),
        (dict(reg_weight=-1.0), "lambda"),
    ],
)
def test_option_errors_name_the_option(kwargs, match):
    with pytest.raises(FoPASMError, match=match):
        FoPASM(8, **kwargs)


def test_functional_errors():
    with pytest.raises(FoPASMError, match="tau"):
        angular_marker(torch.randn(1, 2, 2, 2), torch.randn(1, 1, 2, 2, 2), tau=0)
    with pytest.raises(FoPASMError, match="same shape"):
        subspace_loss(torch.zeros(1, 2), torch.zeros(1, 3))


def test_extra_repr_and_public_api():
    assert "channels=64" in repr(FoPASM(64))
    assert fopasm.__all__ == sorted(fopasm.__all__)
    for name in fopasm.__all__:
        assert hasattr(fopasm, name)


def test_low_pass_is_a_same_size_average_of_the_difference():
    center, aux = randn(0, 1, 4, 5, 6), randn(1, 1, 2, 4, 5, 6)
    d = F.avg_pool2d((aux - center.unsqueeze(1))[0], 3, 1, 1, count_include_pad=False)[None]
    want = d.mean(2, keepdim=True) + 0.07 * torch.logsumexp(d / 0.07, 2, keepdim=True)
    torch.testing.assert_close(angular_marker(center, aux, lowpass=3), want)
    assert not torch.allclose(angular_marker(center, aux), want)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(merge="sum", marker=False), "merge must be"),
        (dict(tau=-1.0, marker=False), "tau must be"),
        (dict(reg_weight=-1.0, regularization=False), "lambda"),
        (dict(drop="x"), "drop must be"),
        (dict(marker_lowpass=True), "odd kernel"),
        (dict(gamma_init="0"), "gamma_init must be"),
    ],
)
def test_options_of_switched_off_parts_are_checked_too(kwargs, match):
    with pytest.raises(FoPASMError, match=match):
        FoPASM(8, **kwargs)


@pytest.mark.parametrize("mixing", ["channel", "full"])
def test_view_fusion_is_the_projection_of_mean_and_max(mixing):
    """The per-channel path computes the grouped 1x1 convolution's map on [mean_i, max_i] without it."""
    from fopasm.fusion import ViewFusion

    fuse = randomize(ViewFusion(8, mixing=mixing, dtype=torch.float64), 0)
    center, aux = randn(0, 2, 8, 4, 5), randn(1, 2, 3, 8, 4, 5)
    pooled = torch.stack([aux.mean(1), aux.amax(1)], 2)  # (b, c, 2, h, w): interleaved per channel
    pooled = pooled.transpose(1, 2) if mixing == "full" else pooled
    torch.testing.assert_close(fuse(center, aux), center + fuse.proj(pooled.flatten(1, 2)))
