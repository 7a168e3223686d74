"""First-order gradients only: the fused ``autograd.Function`` kernels, and a clear error past them.

The CPU's fused Functions (:mod:`fopasm._flat_train`, :mod:`fopasm._flat_update`, the pixel-block
path's) write their backward from saved intermediate results and in-place operators, outside autograd.
Run with ``create_graph=True``, such a backward records a graph through those results that misses
most of the second derivative: differentiating it again gives wrong values, with no warning. Their
``backward`` is decorated with :func:`first_order`, which raises a :class:`~fopasm.FoPASMError` in that
case and leaves the usual backward untouched.

It raises in the backward that records the graph, not in the one that would differentiate it: a
gradient guarded by a node of its own is reachable from the second backward only through the inputs
it happens to depend on, so ``torch.autograd.grad(..., inputs)`` could skip that node and hand back
None (or zero) for a true second derivative. Recording a backward's graph serves no purpose but to
differentiate it again.
"""

from __future__ import annotations

import functools

import torch

from ._errors import FoPASMError

__all__ = ["first_order"]


def first_order(backward):
    """Decorate a custom Function's ``backward``: a :class:`~fopasm.FoPASMError` if autograd records it."""
    name = backward.__qualname__.split(".")[0]

    @functools.wraps(backward)
    def wrapper(ctx, *grad_outputs):
        if torch.is_grad_enabled():  # backward(create_graph=True): a graph of the gradients is asked for
            raise FoPASMError(
                f"FoP-ASM's fused {name} computes first-order gradients only, and this backward was asked to "
                "record a graph of its gradients (create_graph=True, as for a gradient penalty or a "
                "Hessian-vector product), whose derivatives it would get wrong. Run the blocks with "
                "fopasm.impl(\"autograd\") (or FOPASM_IMPL=autograd in the environment): standard operators, "
                "differentiable to any order, the path CUDA takes by default")
        return backward(ctx, *grad_outputs)

    return wrapper
