"""fopasm: FoP-ASM light-field adapters (LFX)."""

from ._errors import FoPASMError

__all__ = ["FoPASMError"]
