"""Errors the example scripts raise and report as one line: a module of its own, so ``cli`` (which
reports them) and ``engine`` (which raises them) import it without importing each other."""

from __future__ import annotations

__all__ = ["NonFiniteLossError"]


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or inf; the message names the step and epoch. Nothing was saved over ``last.pt``."""
