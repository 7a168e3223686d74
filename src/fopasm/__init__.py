"""fopasm: FoP-ASM light-field adapters (LFX, Sec. III-D) as PyTorch modules.

Example:
    >>> import torch, fopasm
    >>> block = fopasm.FoPASM(64)
    >>> out = block(torch.randn(1, 64, 32, 32), torch.randn(1, 4, 64, 32, 32))
    >>> tuple(out.center.shape), tuple(out.aux.shape)
    ((1, 64, 32, 32), (1, 4, 64, 32, 32))
"""

from ._errors import FoPASMError
from . import functional, lightfield
from .block import FoPASM, FoPASMOutput
from .marker import FoPMarker
from .subspace import ManifoldSubspace, SubspaceOutput, SubspaceRegularization

__version__ = "0.1.0"

__all__ = [
    "FoPASM",
    "FoPASMError",
    "FoPASMOutput",
    "FoPMarker",
    "ManifoldSubspace",
    "SubspaceOutput",
    "SubspaceRegularization",
    "functional",
    "lightfield",
]
