"""fopasm: FoP-ASM light-field adapters (LFX, Sec. III-D) as PyTorch modules.

Example:
    >>> import torch, fopasm
    >>> block = fopasm.FoPASM(64)
    >>> out = block(torch.randn(1, 64, 32, 32), torch.randn(1, 4, 64, 32, 32))
    >>> tuple(out.center.shape), tuple(out.aux.shape)
    ((1, 64, 32, 32), (1, 4, 64, 32, 32))
"""

from . import functional, lightfield
from ._errors import FoPASMError
from ._impl import get_impl, impl
from .adapters import (
    adapter_parameter_counts,
    freeze_backbone,
    load_adapter,
    print_trainable_parameters,
    save_adapter,
)
from .block import FoPASM, FoPASMOutput
from .discovery import StageInfo, find_stages
from .fusion import ViewFusion
from .marker import FoPMarker
from .subspace import ManifoldSubspace, SubspaceOutput, SubspaceRegularization
from .wrap import LightFieldBackbone, WrapOutput, wrap

__version__ = "0.1.0"

__all__ = [
    "FoPASM",
    "FoPASMError",
    "FoPASMOutput",
    "FoPMarker",
    "LightFieldBackbone",
    "ManifoldSubspace",
    "StageInfo",
    "SubspaceOutput",
    "SubspaceRegularization",
    "ViewFusion",
    "WrapOutput",
    "adapter_parameter_counts",
    "find_stages",
    "freeze_backbone",
    "functional",
    "get_impl",
    "impl",
    "lightfield",
    "load_adapter",
    "print_trainable_parameters",
    "save_adapter",
    "wrap",
]
