"""Command-line behaviour of the example scripts: errors read like a tool's, not a crash.

A bad flag, a missing or wrongly laid-out ``--data-root``, an unreadable file or a diverging run ends
the script with one line ``error: ...`` on stderr, naming the flag or the path and what was expected,
and exit status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from fopasm import FoPASMError

from .engine import NonFiniteLossError

__all__ = ["ArgumentParser", "EXIT_USAGE", "run_main"]

EXIT_USAGE = 2
#: What a user can cause and fix: bad values, missing or unreadable files, a run that diverged.
USER_ERRORS: tuple[type[BaseException], ...] = (FoPASMError, ValueError, OSError, NonFiniteLossError)


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line, ``error: ... (see PROG --help)``, exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"error: {message} (see {self.prog} --help)\n")


def _one_line(err: BaseException) -> str:
    text = str(err) or type(err).__name__
    if isinstance(err, OSError) and err.filename is not None and str(err.filename) not in text:
        text = f"{err.filename}: {text}"
    return " ".join(text.split())


def run_main(main: Callable[[Sequence[str] | None], Any], argv: Sequence[str] | None = None) -> int:
    """Run a script's ``main(argv)``; turn what a user can fix into one ``error:`` line and exit status 2.

    Errors of the kinds in :data:`USER_ERRORS` are reported without a traceback unless ``--debug`` is
    among the arguments; anything else (a bug) keeps its traceback. Ctrl-C exits 130 with one line.

    Returns:
        The exit status: 0, 2 (a user error) or 130 (interrupted).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        main(argv)
    except KeyboardInterrupt:
        if debug:
            raise
        print("error: interrupted; the last finished epoch is in <out>/last.pt (continue with --resume)",
              file=sys.stderr)
        return 130
    except USER_ERRORS as err:
        if debug:
            raise
        print(f"error: {_one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    return 0

