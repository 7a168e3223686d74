"""The one error class of fopasm, raised for configuration, shape and wrapping mistakes."""


class FoPASMError(ValueError):
    """A bad argument, shape or option given to fopasm.

    It subclasses ``ValueError`` so ``except ValueError`` keeps working; dtype problems raise
    ``TypeError`` instead. Every message names the argument, what was expected and what was received.
    """
