"""The one mapping from library exceptions to the command's message and exit code.

Exit codes (documented in ``surgcalib --help`` and the README):

- 0: success.
- 1: data error: :class:`~surgcalib.errors.DataError` and every other
  :class:`~surgcalib.errors.SurgcalibError` about the data (shapes, values), and files that cannot be
  read or written (:class:`OSError`).
- 2: usage error: a bad option value (Click/Typer's own usage errors, :class:`typer.BadParameter`) and
  :class:`~surgcalib.errors.ConfigError` (a malformed config file or option combination).
- 3: a check that ran and failed (``surgcalib check``: an arm needs recalibrating).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import typer

from surgcalib.errors import ConfigError, SurgcalibError

EXIT_OK = 0
EXIT_DATA = 1
EXIT_USAGE = 2
EXIT_CHECK_FAILED = 3


def exit_code(exc: BaseException) -> int:
    """The exit code of an exception a command body raised (see the module docstring)."""
    return EXIT_USAGE if isinstance(exc, ConfigError) else EXIT_DATA


@contextmanager
def reported_errors() -> Iterator[None]:
    """Run a command body; a surgcalib error or OSError becomes ``error: MESSAGE`` on stderr and its exit
    code. Typer's own usage errors (``typer.BadParameter``) pass through and exit 2 with the usage line."""
    try:
        yield
    except (SurgcalibError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(exit_code(exc)) from None
