"""Properties of the FoP-ASM core against the paper's equations (LFX, Sec. III-D)."""

import copy
import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import fopasm
from fopasm import FoPASM


def randn(seed, *shape, dtype=torch.float64):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def randomize(block, seed=0, std=0.3):
    """Give every parameter, gamma included, a non-trivial value (normal, standard deviation ``std``)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in block.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * std)
    return block


@pytest.fixture(scope="module", autouse=True, params=["flat", "flat-gpu-steps", "blocked"])
def path(request):
    """Every property below holds on every execution path (``fopasm.impl``): whole tensors, pixel blocks, and
    whole tensors with the steps every device but the CPU takes (``torch.logsumexp``, ``native_dropout``,
    GEMMs of any width: the path GPU users train on, here on the CPU)."""
    from fopasm._flat import cpu_steps

    with cpu_steps(request.param != "flat-gpu-steps"), fopasm.impl("blocked" if request.param == "blocked" else "flat"):
        yield request.param


def keep_masks(path, seed, p, center_shape, aux_shape):
    """The dropout keep masks (center, aux, keep rate) a training block on the CPU draws after ``torch.manual_seed(seed)``.

    On the CPU both paths draw sixteen random bits per element (``dropout_keep_mask``): the flat path one
    mask over all views ``(b + b * a, c, n)``, the centers first, the blocked path the aux views' and then
    the center's. (The inputs here are NCHW: the masks are laid out channels-first.) With the other
    devices' steps ``torch.native_dropout`` draws the mask: on the CPU ``bernoulli_(1 - p)`` of a
    tensor laid out like the residuals, ``(b + b * a, c, n)`` in memory.
    """
    from fopasm._update import dropout_keep_mask

    torch.manual_seed(seed)
    (b, a), (c, n) = aux_shape[:2], (center_shape[1], math.prod(center_shape[2:]))
    if path == "flat-gpu-steps":
        keep = torch.empty(b + b * a, c, n).bernoulli_(1 - p)
        return keep[:b].view(center_shape), keep[b:].view(aux_shape), 1 - p
    if path == "flat":
        keep, rate = dropout_keep_mask(torch.Size([b + b * a, c, n]), p, "cpu")
        keep = keep.float()
        return keep[:b].view(center_shape), keep[b:].view(aux_shape), rate
    keep_aux, rate = dropout_keep_mask(torch.Size([b * a, c, n]), p, "cpu")
    keep_c, _ = dropout_keep_mask(torch.Size([b, c, n]), p, "cpu")
    return keep_c.view(center_shape).float(), keep_aux.view(aux_shape).float(), rate


# The rewrite's guard: the core properties run at least 100 examples whatever the profile says.
core = settings(max_examples=max(100, settings.default.max_examples))
shapes = st.tuples(st.integers(1, 3), st.integers(0, 4), st.integers(1, 12), st.integers(1, 7), st.integers(1, 7))


def naive_block(block, center, aux, keep=None):
    """FoP-ASM written from the equations, one view at a time, with explicit concatenations.

    ``keep``: optional dropout keep masks ``(center (b, c, h, w), aux (b, a, c, h, w), keep rate)``.
    """
    mk, sub = block.marker, block.subspace
    views = [center] + [aux[:, s] for s in range(aux.shape[1])]
    r_star = [center]
    for x in views[1:]:
        d = x - center
        a_s = d.sum(1, keepdim=True) / d.shape[1]
        p_s = mk.tau * torch.log(torch.exp(d / mk.tau).sum(1, keepdim=True))
        pools = [t for t, on in ((a_s, mk.mean_pool), (p_s, mk.lse_pool)) if on]
        phi = pools[0] if len(pools) == 1 else (a_s + p_s if mk.merge == "add" else torch.cat([a_s, p_s], 1))
        z = F.conv2d(phi, mk.proj.weight, mk.proj.bias)
        h = F.gelu(F.conv2d(torch.cat([z, x], 1), mk.down.weight, mk.down.bias))
        r_star.append(F.conv2d(h, mk.up.weight, mk.up.bias))
    masks = [None] * len(views) if keep is None else \
        [keep[0]] + [keep[1][:, s] for s in range(aux.shape[1])]
    out, loss = [], 0.0
    for i, (x, r, m) in enumerate(zip(views, r_star, masks)):
        if not sub.project:
            r_s = r
            if i == 0:
                out.append(x)
                continue
        else:
            r_s = F.conv2d(F.conv2d(r, sub.down.weight, sub.down.bias), sub.up.weight, sub.up.bias)
        r_drop = r_s if m is None else r_s * m / keep[2]
        out.append(x + sub.gamma * r_drop)
        loss = loss + ((r - r_s) ** 2).sum()
    n = len(views) * center[0].numel() * center.shape[0]
    aux_out = torch.stack(out[1:], 1) if len(out) > 1 else aux
    loss = loss / n * (block.reg.weight if block.reg is not None else 0.0)
    return out[0], aux_out, torch.as_tensor(loss, dtype=center.dtype)


def reference_grads(block, center, aux, keep=None):
    """The same for the naive reference, with the block's parameters' gradients appended."""
    params = list(block.parameters())
    center, aux = center.clone().requires_grad_(), aux.clone().requires_grad_()
    out = naive_block(block, center, aux, keep)
    g = torch.Generator().manual_seed(0)
    gc, ga = (torch.randn(t.shape, generator=g).to(t.dtype) for t in out[:2])
    loss = (out[0] * gc).sum() + (out[1] * ga).sum() + 3.0 * out[2]
    return [t.detach() for t in out], torch.autograd.grad(loss, [center, aux] + params, allow_unused=True)


def gamma_terms(block, x, y, out):
    """``sum |g * r_drop|`` over every element, the magnitudes of the terms of gamma's gradient in
    :func:`block_grads` (its output gradients ``g``), from the outputs: ``r_drop = (out - in) / gamma``."""
    g = torch.Generator().manual_seed(0)  # the output gradients of block_grads
    gc, ga = (torch.randn(t.shape, generator=g).double() for t in out[:2])
    terms = (gc * (out[0].double() - x.double())).abs().sum() + (ga * (out[1].double() - y.double())).abs().sum()
    return terms.item() / abs(block.subspace.gamma.item())


def assert_param_grads_close(block, x, y, out, got_grads, want_grads, scaled=1e-4):
    """The parameters' float32 gradients of :func:`block_grads` (from index 2) against ``want_grads``.

    Each is a sum over every pixel: to ``scaled`` of its largest entry. gamma's sums ``g * r_drop`` over
    every element of every view, and the terms cancel (``|sum| ~1`` from terms summing to ~1e4 in
    magnitude), so its error is measured against the terms' magnitudes: ``sum |g * (out - in)| / |gamma|``
    (:func:`gamma_terms`, ``out`` the reference's outputs for inputs ``x``, ``y``), 16 float32 epsilons of
    it. Its error against the sum itself follows the BLAS's order of summation, which differs between CPUs.
    """
    gi = 2 + [n for n, _ in block.named_parameters()].index("subspace.gamma")
    others = [i for i in range(2, len(got_grads)) if i != gi]
    assert_all_close([got_grads[i] for i in others], [want_grads[i] for i in others], scaled=scaled)
    terms = gamma_terms(block, x, y, out)
    err = abs(got_grads[gi].item() - want_grads[gi].item())
    assert err <= 16 * torch.finfo(torch.float32).eps * max(terms, 1.0), (err, terms)


def block_grads(block, center, aux):
    params = list(block.parameters())
    center, aux = center.clone().requires_grad_(), aux.clone().requires_grad_()
    out = block(center, aux)
    g = torch.Generator().manual_seed(0)
    gc, ga = (torch.randn(t.shape, generator=g).to(t.dtype) for t in out[:2])
    loss = (out[0] * gc).sum() + (out[1] * ga).sum() + 3.0 * out[2]
    return [t.detach() for t in out], torch.autograd.grad(loss, [center, aux] + params, allow_unused=True)


def assert_all_close(got, want, scaled=None, **tol):
    """assert_close on each pair; ``scaled=eps``: ``|got - want| <= eps * max(1, max|want|)`` per tensor instead."""
    for i, (a, b) in enumerate(zip(got, want)):
        if a is None or b is None:
            assert (a is None or not a.abs().sum()) and (b is None or not b.abs().sum()), i
            continue
        if scaled is not None:
            tol = dict(rtol=0.0, atol=scaled * max(1.0, b.abs().max().item() if b.numel() else 1.0))
        torch.testing.assert_close(a, b.to(a.dtype), **tol, msg=lambda m, i=i: f"tensor {i}: {m}")


@given(shapes, st.integers(0, 2**16))
def test_output_shapes_equal_input_shapes(shape, seed):
    b, a, c, h, w = shape
    block = randomize(FoPASM(c, dtype=torch.float64), seed)
    out = block(randn(seed, b, c, h, w), randn(seed + 1, b, a, c, h, w))
    assert out.center.shape == (b, c, h, w) and out.aux.shape == (b, a, c, h, w) and out.reg_loss.shape == ()


@given(shapes, st.integers(0, 2**16))
def test_gamma_zero_is_exact_identity(shape, seed):
    b, a, c, h, w = shape
    block = FoPASM(c).train()  # dropout on: still exact, since gamma multiplies the whole residual
    center, aux = randn(seed, b, c, h, w, dtype=torch.float32), randn(seed + 1, b, a, c, h, w, dtype=torch.float32)
    out = block(center, aux)
    assert torch.equal(out.center, center) and torch.equal(out.aux, aux)


ABLATIONS = [{}, dict(merge="cat"), dict(mean_pool=False), dict(lse_pool=False), dict(merge="cat", lse_pool=False),
             dict(manifold=False), dict(regularization=False), dict(reg_weight=0.5), dict(bias=False)]


@core
@given(shapes, st.integers(0, 2**16), st.sampled_from(ABLATIONS), st.booleans())
def test_matches_naive_per_view_reference(shape, seed, options, train):
    """Outputs, loss and every gradient equal the per-view equations (float64, dropout off)."""
    b, a, c, h, w = shape
    block = randomize(FoPASM(c, drop=0.0, dtype=torch.float64, **options), seed).train(train)
    center, aux = randn(seed, b, c, h, w), randn(seed + 1, b, a, c, h, w)
    got, got_grads = block_grads(block, center, aux)
    want, want_grads = reference_grads(block, center, aux)
    assert_all_close(got, want)
    assert_all_close(got_grads, want_grads)


@core
@given(st.integers(1, 2), st.integers(0, 4), st.sampled_from([8, 32, 64]), st.integers(1, 9), st.integers(0, 2**16),
       st.sampled_from([0.0, 0.1, 0.5]))
def test_float32_matches_reference_with_dropout(path, b, a, c, hw, seed, drop):
    """float32 to 1e-5 of each tensor's scale (parameter gradients, sums over every pixel, 1e-4), dropout on.

    The reference uses the block's own keep masks (the same random draws) and runs in float64 on the
    same float32 values, so the error measured is fopasm's own (without dropout the previous release
    was up to 1.7e-5 off by the same measure).
    """
    block = randomize(FoPASM(c, drop=drop), seed).train()
    center, aux = randn(seed, b, c, hw, hw + 1, dtype=torch.float32), randn(seed + 1, b, a, c, hw, hw + 1,
                                                                               dtype=torch.float32)
    keep = keep_masks(path, seed, drop, center.shape, aux.shape) if drop > 0 else None
    torch.manual_seed(seed)
    got, got_grads = block_grads(block, center, aux)
    # The reference in float64 from the same float32 values: the error measured is fopasm's alone.
    ref = copy.deepcopy(block).double()
    keep = None if keep is None else (keep[0].double(), keep[1].double(), keep[2])
    want, want_grads = reference_grads(ref, center.double(), aux.double(), keep)
    assert_all_close(got, want, scaled=1e-5)
    # The blocked path's backward rebuilds the views X from its output, X = X^ - gamma keep / rate r
    # (InputFromOutput, a copy of the views fewer kept): X^'s rounding enters S = (X - X_c) / tau, so its
    # input gradients are ~3x further off (b=1, a=3, c=64, 7x8, seed 334, p=0.5: 1.21e-5, 3.8e-6 with
    # the block checkpointed, which keeps X; the flat path 6e-7).
    assert_all_close(got_grads[:2], want_grads[:2], scaled=2e-5 if path == "blocked" else 1e-5)
    assert_param_grads_close(block, center, aux, want, got_grads, want_grads)


def test_dropout_drops_the_residual_at_rate_p():
    block = randomize(FoPASM(16, drop=0.3), 0).train()
    x, y = torch.randn(2, 16, 20, 20), torch.randn(2, 3, 16, 20, 20)
    out = block(x, y)
    dropped = (out.aux == y).float().mean().item()
    assert abs(dropped - 0.3) < 0.01, dropped
    assert torch.equal(block.eval()(x, y).aux, block(x, y).aux)  # eval: no dropout, deterministic


def _nhwc(t):
    """Whether the channels of each pixel are contiguous in memory (``(..., c, h, w)`` maps)."""
    return t.movedim(-3, -1).is_contiguous()


@pytest.mark.parametrize("center_cl", [True, False])
@pytest.mark.parametrize("options", ABLATIONS[:6])
def test_channels_last_inputs_give_the_same_result(options, center_cl):
    """NHWC stage layouts (wrap hands them over as permuted views; in LFX NHWC views beside an NCHW
    center): same values, no layout assumption; the outputs and aux's gradient in the inputs' layouts."""
    block = randomize(FoPASM(16, drop=0.0, **options), 1).train()
    g = torch.Generator().manual_seed(0)  # (float32 sums in another order: seeded, so a run is reproducible)
    x, y = torch.randn(2, 16, 5, 7, generator=g), torch.randn(2, 3, 16, 5, 7, generator=g)
    x_cl = x.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2) if center_cl else x
    y_cl = y.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
    dropping = randomize(FoPASM(16, **options), 1).train()  # (dropout masks take the layout of what they mask)
    y_leaf, grads = y_cl.clone().requires_grad_(), []
    y_leaf.register_hook(grads.append)  # the gradient as it arrives (.grad is copied into the leaf's layout)
    out = dropping(x_cl, y_leaf)
    assert (_nhwc(out.center), _nhwc(out.aux)) == (center_cl, True)
    (out.center.sum() + out.aux.sum() + out.reg_loss).backward()
    assert _nhwc(grads[0]), grads[0].stride()
    got, want = block_grads(block, x_cl, y_cl)[1], block_grads(block, x, y)[1]
    assert_all_close(got[:2], want[:2], rtol=1e-5, atol=1e-6)
    # Parameter gradients are float32 sums over every pixel, accumulated in another order per layout
    # (gamma's with much cancellation): to 1e-5 of each one's scale.
    assert_all_close(got[2:], want[2:], scaled=1e-5)
    assert_all_close(block(x_cl, y_cl), block(x, y), rtol=1e-5, atol=1e-6)


@given(shapes, st.integers(0, 2**16))
def test_permuting_aux_views_permutes_outputs(shape, seed):
    b, a, c, h, w = shape
    assume(a >= 2)
    block = randomize(FoPASM(c, dtype=torch.float64), seed).eval()
    center, aux = randn(seed, b, c, h, w), randn(seed + 1, b, a, c, h, w)
    perm = torch.randperm(a, generator=torch.Generator().manual_seed(seed))
    out, out_p = block(center, aux), block(center, aux[:, perm])
    torch.testing.assert_close(out_p.aux, out.aux[:, perm])
    torch.testing.assert_close(out_p.center, out.center)


@given(shapes, st.integers(0, 2**16), st.integers(1, 3))
def test_views_at_once_equal_views_in_groups(shape, seed, group):
    b, a, c, h, w = shape
    block = randomize(FoPASM(c, dtype=torch.float64), seed).eval()
    center, aux = randn(seed, b, c, h, w), randn(seed + 1, b, a, c, h, w)
    whole = block(center, aux)
    parts = [block(center, aux[:, i:i + group]) for i in range(0, a, group)]
    if parts:
        torch.testing.assert_close(torch.cat([p.aux for p in parts], 1), whole.aux)
    torch.testing.assert_close(block(center, aux[:, :0]).center, whole.center)


def printed_macs(block, a, n):
    """Multiply-accumulates of the equations as printed: W_q, W_down, W_up per auxiliary view, the subspace per view."""
    mk, sub = block.marker, block.subspace
    marker = mk.proj.in_channels * mk.embed_dim + mk.down.in_channels * mk.hidden_dim + mk.hidden_dim * mk.channels
    return a * n * marker + (a + 1) * n * 2 * sub.channels * sub.rank


def test_parameters_and_macs_reproduce_the_paper(path):
    from torch.utils.flop_counter import FlopCounterMode
    paper = {64: 3.52e3, 128: 11.10e3, 320: 66.06e3, 512: 167e3}
    sizes = {64: (120, 160), 128: (60, 80), 320: (30, 40), 512: (15, 20)}
    from fopasm._flat import cpu_steps
    total, macs, computed, device_steps = 0, 0, 0, 0
    for c, expected in paper.items():
        block = FoPASM(c).eval()
        n = sum(p.numel() for p in block.parameters())
        assert abs(n - expected) / expected < 0.03, (c, n)
        total += n
        h, w = sizes[c]
        macs += printed_macs(block, 4, h * w)
        for steps in (True, False):
            with cpu_steps(steps), FlopCounterMode(display=False) as counter:
                block(torch.zeros(1, c, h, w), torch.zeros(1, 4, c, h, w))
            if steps:
                computed += counter.get_total_flops() / 2
            else:
                device_steps += counter.get_total_flops() / 2
    assert abs(total - 0.248e6) / 0.248e6 < 0.02, total
    assert abs(macs - 1.043e9) / 1.043e9 < 0.05, macs
    # The blocked path computes the same maps with fewer (W_q folded into W_down, the residuals kept
    # factored); the flat path as every device but the CPU runs it computes the equations as printed,
    # in fewer operators; on the CPU it folds W_q (no embed_dim-wide Z over the pixels).
    if path == "blocked":
        assert computed < 0.8 * macs, (computed, macs)
    else:
        assert device_steps == macs, (device_steps, macs)
        assert 0.8 * macs < computed < macs, (computed, macs)


@pytest.mark.parametrize("options", ABLATIONS + [dict(marker_lowpass=3), dict(residual_lowpass=3), dict(marker=False)])
def test_gradcheck_float64(options):
    block = randomize(FoPASM(4, embed_dim=3, rank=2, drop=0.0, dtype=torch.float64, **options), 1)
    center = randn(0, 1, 4, 3, 2).requires_grad_()
    aux = randn(1, 1, 2, 4, 3, 2).requires_grad_()
    params = [p for p in block.parameters()]

    def f(center, aux, *weights):  # the weights are the block's own tensors: gradcheck perturbs them in place
        out = block(center, aux)
        return out.center, out.aux, out.reg_loss

    assert torch.autograd.gradcheck(f, (center, aux, *params))


def test_gradients_reach_every_parameter():
    block = FoPASM(16)
    with torch.no_grad():
        block.gamma.fill_(0.5)
    out = block(torch.randn(2, 16, 5, 5), torch.randn(2, 3, 16, 5, 5))
    (out.center.sum() + out.aux.sum() + out.reg_loss).backward()
    for name, p in block.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


@pytest.mark.usefixtures("fresh_dynamo")
def test_compile_fullgraph_equals_eager():
    block = randomize(FoPASM(16), 2).eval()
    x, y = torch.randn(2, 16, 6, 7), torch.randn(2, 3, 16, 6, 7)
    compiled = torch.compile(block, fullgraph=True, backend="aot_eager")
    for got, want in zip(compiled(x, y), block(x, y)):
        torch.testing.assert_close(got, want)


@pytest.mark.usefixtures("fresh_dynamo")
def test_compile_fullgraph_training_equals_eager():
    """The fused autograd Functions trace: forward and backward under torch.compile(fullgraph=True)."""
    block = randomize(FoPASM(16, drop=0.0), 2).train()
    x, y = torch.randn(2, 16, 6, 7), torch.randn(2, 3, 16, 6, 7)
    compiled = torch.compile(block, fullgraph=True, backend="aot_eager")
    got, want = block_grads(compiled, x, y), block_grads(block, x, y)
    assert_all_close(got[0], want[0])
    assert_all_close(got[1], want[1], scaled=1e-5)  # float32 sums over every pixel (see above)


def nhwc_views(b, a, c, h, w):
    """Auxiliary views laid out channels-last, as LFX's hub hands them to the blocks."""
    return torch.randn(b, a, h, w, c).permute(0, 1, 4, 2, 3)


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
@pytest.mark.usefixtures("fresh_dynamo")
def test_compile_dynamic_shapes_equals_eager(layout):
    """Compiled once with symbolic shapes, the block serves maps of other sizes (as when a model trained on
    crops evaluates whole images): the layout checks guard on Python bools, not symbolic expressions, which
    sympy refused to compare (torch 2.14: "BooleanAtom not allowed in this context")."""
    block = randomize(FoPASM(16, drop=0.0), 2).train()
    compiled = torch.compile(block, dynamic=True, backend="aot_eager")
    for h, w in [(6, 7), (5, 4), (3, 3)]:
        torch.manual_seed(h)  # fixed inputs: gamma's gradient cancels, and its relative error varies with them
        x = torch.randn(2, 16, h, w)
        y = nhwc_views(2, 3, 16, h, w) if layout == "nhwc" else torch.randn(2, 3, 16, h, w)
        got, want = block_grads(compiled, x, y), block_grads(block, x, y)
        assert_all_close(got[0], want[0])
        assert got[0][1].stride() == want[0][1].stride()  # the views come back in their layout
        assert_all_close(got[1], want[1], scaled=1e-5)


def test_export_succeeds():
    block = randomize(FoPASM(16), 2).eval()
    x, y = torch.randn(2, 16, 6, 7), torch.randn(2, 3, 16, 6, 7)
    program = torch.export.export(block, (x, y))
    for got, want in zip(program.module()(x, y), block(x, y)):
        torch.testing.assert_close(got, want)


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
def test_export_with_dynamic_batch_views_and_map_size(layout):
    """One exported program serves other batch sizes, view counts and map sizes: nothing in the block
    specializes a size (a split by quotients of sizes once fixed h and w to the example's)."""
    torch.manual_seed(0)
    block = randomize(FoPASM(16), 2).eval()
    dim = torch.export.Dim
    b, a, h, w = dim("b", min=1, max=16), dim("a", min=2, max=9), dim("h", min=2, max=64), dim("w", min=2, max=64)
    views = nhwc_views if layout == "nhwc" else (lambda *s: torch.randn(*s))
    program = torch.export.export(block, (torch.randn(2, 16, 6, 8), views(2, 3, 16, 6, 8)),
                                  dynamic_shapes=({0: b, 2: h, 3: w}, {0: b, 1: a, 3: h, 4: w}))
    for shape in [(2, 3, 6, 8), (1, 5, 10, 5), (3, 2, 4, 4)]:
        x, y = torch.randn(shape[0], 16, *shape[2:]), views(shape[0], shape[1], 16, *shape[2:])
        for got, want in zip(program.module()(x, y), block(x, y)):
            torch.testing.assert_close(got, want)


def test_block_finite_under_bf16_autocast():
    block = randomize(FoPASM(16), 0)
    x, y = torch.randn(1, 16, 4, 4) * 1e4, torch.randn(1, 2, 16, 4, 4) * 1e4
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = block(x, y)
    assert all(torch.isfinite(t).all() for t in out)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=["bf16", "fp16"])
@pytest.mark.parametrize("seed", [0, 47])
def test_block_under_cpu_autocast_is_close_to_float32(dtype, seed):
    """The comparison tests/test_cuda.py makes on a GPU, under the CPU's autocast, on every path.

    Outputs within 3e-2 (bf16) or 8e-3 (fp16) of each tensor's scale, gradients within twice that (1/tau = 14
    amplifies the pooled term's rounding; the bounds are about 8 epsilons of each type). Gamma's gradient, a
    sum over every element that cancels (seed 47: |grad| 12 from terms of 7.7e4 in magnitude), within a
    tenth of the bound of its terms' magnitudes. The views and the loss stay float32, as they came in: the
    update is a residual one (the blocked path once returned 16-bit views without dropout, float32 with).
    """
    tol = {torch.bfloat16: 3e-2, torch.float16: 8e-3}[dtype]
    torch.manual_seed(seed)
    block = randomize(FoPASM(64, drop=0.0), 0).train()
    x, y = torch.randn(1, 64, 12, 10), torch.randn(1, 4, 64, 12, 10)
    want, want_grads = block_grads(block, x, y)
    with torch.autocast("cpu", dtype=dtype):
        got, got_grads = block_grads(block, x, y)
    assert [t.dtype for t in got] == [torch.float32] * 3  # a residual update keeps its input's dtype
    assert all(t is None or torch.isfinite(t).all() for t in [*got, *got_grads])
    assert_all_close(got, want, scaled=tol)
    gi = 2 + [n for n, _ in block.named_parameters()].index("subspace.gamma")
    others = [i for i in range(len(got_grads)) if i != gi]
    assert_all_close([got_grads[i] for i in others], [want_grads[i] for i in others], scaled=2 * tol)
    err, terms = abs(got_grads[gi].item() - want_grads[gi].item()), gamma_terms(block, x, y, want)
    assert err <= tol / 10 * terms, (err, terms)


def test_center_only_and_none_aux():
    block = randomize(FoPASM(8), 0).eval()
    x = torch.randn(2, 8, 4, 4)
    a, b = block(x, None), block(x, torch.empty(2, 0, 8, 4, 4))
    assert a.aux.shape == (2, 0, 8, 4, 4) and torch.equal(a.center, b.center)


@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
@pytest.mark.parametrize("options", [{}, {"checkpoint": True}, {"marker": False}, {"merge": "cat"}])
def test_an_empty_batch_gives_empty_outputs_and_a_zero_loss(options, layout, train):
    """Batch 0 (as convolutions take it): the shapes back, a loss of 0 (``subspace_loss`` of no pixels), and
    a backward; it raised ZeroDivisionError on the flat path and gave a NaN loss on the blocked one."""
    block = randomize(FoPASM(8, **options), 0).train(train)
    center, aux = torch.randn(0, 8, 4, 5), torch.randn(0, 3, 8, 4, 5)
    aux = (aux.movedim(-3, -1).contiguous().movedim(-1, -3) if layout == "NHWC" else aux).requires_grad_()
    center.requires_grad_()
    out = block(center, aux)
    assert out.center.shape == center.shape and out.aux.shape == aux.shape and out.reg_loss.item() == 0.0
    (out.center.sum() + out.aux.sum() + out.reg_loss).backward()
    assert center.grad.shape == center.shape and aux.grad.shape == aux.shape
    with torch.no_grad():
        assert block(center, aux, need_loss=False).reg_loss is None


def test_ablations_run_and_low_pass_keeps_shape():
    x, y = torch.randn(1, 16, 5, 6), torch.randn(1, 3, 16, 5, 6)
    for kw in [dict(marker=False), dict(manifold=False), dict(mean_pool=False), dict(lse_pool=False),
               dict(merge="cat"), dict(marker_lowpass=3), dict(residual_lowpass=5), dict(tau=1.0)]:
        out = randomize(FoPASM(16, **kw), 0)(x, y)
        assert out.center.shape == x.shape and out.aux.shape == y.shape, kw


def test_manifold_off_leaves_center_and_updates_aux():
    block = randomize(FoPASM(8, manifold=False, drop=0.0), 0)
    x, y = torch.randn(1, 8, 3, 3), torch.randn(1, 2, 8, 3, 3)
    out = block(x, y)
    assert torch.equal(out.center, x)
    torch.testing.assert_close(out.aux, y + block.gamma * block.marker(x, y))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_reg_loss_dtype_does_not_depend_on_the_switch(dtype):
    x, y = torch.randn(1, 8, 3, 3, dtype=dtype), torch.randn(1, 2, 8, 3, 3, dtype=dtype)
    on = FoPASM(8, dtype=dtype)(x, y).reg_loss
    off = FoPASM(8, regularization=False, dtype=dtype)(x, y).reg_loss
    assert on.dtype == off.dtype


@pytest.mark.parametrize("path", ["auto", "flat", "blocked"])
def test_checkpointed_block_gives_the_same_outputs_and_gradients(path):
    """Also with the path forced by ``fopasm.impl``: backward, which recomputes the block, runs outside
    the ``with`` and must take the forward's path (else a different number of tensors is saved)."""
    x, y = torch.randn(2, 16, 5, 6), torch.randn(2, 3, 16, 5, 6)
    grads = []
    for checkpoint in (False, True):
        block = randomize(FoPASM(16, checkpoint=checkpoint), 4).train()
        torch.manual_seed(0)  # the same dropout draws; checkpoint replays them in backward
        with fopasm.impl(path):
            out = block(x, y)
        (out.center.sum() + out.aux.square().sum() + out.reg_loss).backward()
        grads.append([out.center.detach(), out.aux.detach()] + [p.grad for p in block.parameters()])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("channels_last", [False, True])
def test_large_maps_take_the_blocked_path_with_the_same_result(channels_last):
    """Maps over 4 Mi floats run block by block over pixels: the same values and gradients."""
    from fopasm._ops import _pixel_blocks

    c, h, w = 16, 128, 160
    assert len(_pixel_blocks(h * w, 4 * c)) > 1
    with fopasm.impl("auto"):  # the choice itself: CPU and a map over 4 Mi floats
        _large_maps_blocked(c, h, w, channels_last)


def _large_maps_blocked(c, h, w, channels_last):
    block = randomize(FoPASM(c, drop=0.0, dtype=torch.float64), 3).train()
    center, aux = randn(0, 1, c, h, w), randn(1, 1, 4, c, h, w)
    if channels_last:
        aux = aux.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
    got, got_grads = block_grads(block, center, aux)
    want, want_grads = reference_grads(block, center, aux)
    assert_all_close(got, want)
    assert_all_close(got_grads, want_grads)
    assert_all_close(block.eval()(center, aux), naive_block(block, center, aux))
    block.subspace.drop.p = 0.3
    out, ref = block.train()(center, aux), block.eval()(center, aux)
    kept = out.aux != aux
    assert abs(1 - kept.double().mean().item() - 0.3) < 0.01
    rate = 1 - round(0.3 * 65536) / 65536
    torch.testing.assert_close((out.aux - aux)[kept], (ref.aux - aux)[kept] / rate)


@pytest.mark.parametrize("options", [
    {}, {"merge": "cat"}, {"mean_pool": False}, {"lse_pool": False}, {"marker": False}, {"manifold": False},
    {"regularization": False}, {"marker_lowpass": 3}, {"residual_lowpass": 3}, {"bias": False},
    {"checkpoint": True}, {"act_layer": torch.nn.ReLU},
], ids=repr)
def test_a_training_step_frees_its_outputs_on_every_path(options):
    """Every ablation switch, on every path, NCHW and NHWC views: once a training step's outputs are dropped
    nothing keeps them alive (a reference cycle through autograd's graph would leak them each step)."""
    import gc
    import weakref

    for nhwc in (False, True):
        block = FoPASM(8, gamma_init=0.2, **options).train()
        center = torch.randn(2, 8, 5, 6, requires_grad=True)
        aux = torch.randn(2, 3, 5, 6, 8).permute(0, 1, 4, 2, 3) if nhwc else torch.randn(2, 3, 8, 5, 6)
        aux = aux.detach().requires_grad_()
        out = block(center, aux)
        loss = out.center.square().sum() + out.aux.square().sum()
        (loss if out.reg_loss is None else loss + out.reg_loss).backward()
        refs = [weakref.ref(t) for t in out if t is not None and t is not center and t is not aux]
        del out, loss
        gc.collect()
        assert refs and [r() for r in refs if r() is not None] == [], nhwc
