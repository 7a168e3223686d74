"""Reading and writing a stage's feature map: its layout, and the structure it comes in.

A stage hands its map as ``NCHW`` ``(b, c, h, w)``, ``NHWC`` ``(b, h, w, c)`` or tokens ``NLC``
``(b, h*w, c)``, either bare or as the first item of a tuple (transformers' SegFormer patch
embeddings return ``(tokens, height, width)``, its layers ``(tokens, attentions)``) or of a
``ModelOutput``-like mapping. :func:`first_tensor` reads the map, :func:`replace_first` puts a new
one back in the same structure, so the module's caller gets what it expects.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from torch import Tensor

from ._errors import FoPASMError

__all__ = ["first_tensor", "from_nchw", "replace_first", "to_nchw"]


def first_tensor(output: object) -> Tensor | None:
    """The feature tensor of a module's output: the output itself, or the first item of a tuple/mapping."""
    if isinstance(output, Tensor):
        return output
    if isinstance(output, (tuple, list)) and output:
        first = output[0]
    elif isinstance(output, Mapping) and output:
        first = next(iter(output.values()))
    else:
        return None
    return first if isinstance(first, Tensor) else None


def replace_first(output: object, tensor: Tensor) -> object:
    """``output`` with its feature tensor (see :func:`first_tensor`) replaced by ``tensor``, same structure."""
    if isinstance(output, Tensor):
        return tensor
    if isinstance(output, list):
        return [tensor, *output[1:]]
    if isinstance(output, tuple):
        rest = output[1:]
        return type(output)(tensor, *rest) if hasattr(output, "_fields") else (tensor, *rest)
    if isinstance(output, Mapping):
        # a ModelOutput is a dataclass and an OrderedDict: rebuild it from its keyword fields
        items = dict(output)
        items[next(iter(items))] = tensor
        return type(output)(**items)
    raise FoPASMError(f"cannot write a feature map back into a module output of type {type(output).__name__}")


def token_hw(n: int, size: tuple[int, int], stride: int) -> tuple[int, int]:
    """``(h, w)`` of ``n`` tokens at ``stride`` of an input of ``size`` (floor or ceil division)."""
    for h in (math.ceil(size[0] / stride), size[0] // stride):
        for w in (math.ceil(size[1] / stride), size[1] // stride):
            if h * w == n:
                return h, w
    raise FoPASMError(f"{n} tokens do not form a grid at stride {stride} of a {size[0]}x{size[1]} input")


def to_nchw(x: Tensor, layout: str, size: tuple[int, int], stride: int) -> Tensor:
    """``NHWC`` ``(b, h, w, c)`` or tokens ``(b, h*w, c)`` to ``(b, c, h, w)``."""
    if layout == "NHWC":
        return x.permute(0, 3, 1, 2)
    if layout == "NLC":
        h, w = token_hw(x.shape[1], size, stride)
        return x.transpose(1, 2).unflatten(2, (h, w))
    return x


def from_nchw(x: Tensor, layout: str) -> Tensor:
    """``(b, c, h, w)`` back to ``layout``, contiguous so the backbone's ``view`` calls keep working."""
    if layout == "NHWC":
        return x.permute(0, 2, 3, 1).contiguous()
    if layout == "NLC":
        return x.flatten(2).transpose(1, 2).contiguous()
    return x
