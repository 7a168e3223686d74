"""torch.compile of a whole LFX model equals eager: inference, and the gradients of a training step.

LFX-B2 (the paper's model) at 64x64 on the CPU with backend "aot_eager" (Dynamo's graphs through AOT
autograd, run by eager kernels): inductor took 290 s for LFX-B0's forward alone on this project's shared
2-core machine (its C++ kernels compile one by one; the training graphs take longer still), where this
test takes 45-70 s in all. tests/test_cuda.py runs the same comparison (LFX-B0) with inductor on a GPU.
"""

import pytest
import torch
import torch.nn.functional as F

from fopasm import FoPASM
from lfx.models import build_lfx


def lfx_model(device="cpu", seed=0, variant="b2"):
    """LFX (MiT-B2 by default) with random weights, 5 views, 14 classes, no randomness in training mode
    (stochastic depth, FoP-ASM dropout and the head's Dropout2d off) and gamma = 0.5 in every block, so
    that FoP-ASM's own gradients are not zero."""
    torch.manual_seed(seed)
    model = build_lfx("seg", variant, num_views=5, num_classes=14, drop_path_rate=0.0, drop=0.0)
    for m in model.modules():
        if isinstance(m, torch.nn.Dropout2d | torch.nn.Dropout):
            m.p = 0.0
        if isinstance(m, FoPASM):
            with torch.no_grad():
                m.gamma.fill_(0.5)
    return model.to(device)


def lfx_b0(device="cpu", seed=0):
    return lfx_model(device, seed, "b0")


def inputs(device="cpu", size=(64, 64), batch=1):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(batch, 5, 3, *size, generator=g)
    return x.to(device), torch.randint(0, 14, (batch, *size), generator=g).to(device)


def train_grads(model, params, x, target):
    """Logits, reg_loss and parameter gradients of one training forward and backward."""
    model.train()
    out = model(x)
    loss = F.cross_entropy(out.logits.float(), target) + out.reg_loss
    grads = torch.autograd.grad(loss, params)
    return out.logits.detach(), out.reg_loss.detach(), grads


def assert_logits_close(got, want):
    """Within 1e-4 relative, or 1e-5 of the largest logit: eager on the CPU computes the blocks' narrow
    GEMMs transposed (``fopasm._flat._lin``), the compiled graph as written, so sums run in another
    order (about 3e-5 apart on logits up to ~30 here)."""
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5 * want.abs().max().item())


def assert_grads_close(got, want, rel=1e-4):
    """Each gradient within ``rel`` of its own largest entry (sums over every pixel, in another order), or of
    1/100 of the model's largest gradient where its own is smaller: some gradients are zero in exact
    arithmetic (a conv bias before a BatchNorm) and hold only roundoff."""
    floor = max(b.abs().max().item() for b in want) / 100
    for (name, a), b in zip(got, want):
        scale = max(b.abs().max().item(), floor)
        torch.testing.assert_close(a, b, rtol=0.0, atol=rel * scale, msg=lambda m, name=name: f"{name}: {m}")


@pytest.mark.slow
def test_compiled_lfx_equals_eager_in_inference_and_training():
    model = lfx_model()
    x, target = inputs()
    compiled = torch.compile(model, backend="aot_eager")
    model.eval()
    with torch.no_grad():
        want, got = model(x), compiled(x)
    assert_logits_close(got.logits, want.logits)
    torch.testing.assert_close(got.reg_loss, want.reg_loss, rtol=1e-4, atol=1e-7)
    assert want.reg_loss > 0  # the blocks are on and their loss is compared, not two zeros

    names, params = zip(*model.named_parameters())
    want = train_grads(model, params, x, target)
    got = train_grads(compiled, params, x, target)
    assert_logits_close(got[0], want[0])
    torch.testing.assert_close(got[1], want[1], rtol=1e-4, atol=1e-7)
    adapter = [i for i, n in enumerate(names) if ".marker." in n or ".subspace." in n]
    assert adapter and all(want[2][i].abs().sum() > 0 for i in adapter)  # FoP-ASM's weights learn
    assert_grads_close(zip(names, got[2]), want[2])
