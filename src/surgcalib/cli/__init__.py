"""The ``surgcalib`` command: one Typer app, one small module per subcommand.

Every module in this package (other than this one and the ``_``-prefixed helpers) registers its
command(s) on :data:`app` when imported; :func:`main` imports them all. Commands parse options and call
the library; they compute nothing themselves. Command modules import numpy, torch, numba and OpenCV
inside the command functions only, so that ``surgcalib --help`` stays fast.

One grammar for every command: the data root is the positional ``DATA``; ``--video N`` picks one
trajectory, ``--videos 1-4,7`` several; ``--out`` names what is written; ``--frames`` is always a slice
``start:stop:step``; ``--masks`` is always a root laid out as a data root
(``MASKS/<video:06d>/masks_left/frame{N}.png``, what ``detect`` and ``segment`` write).
"""

from __future__ import annotations

import importlib
import pkgutil
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as package_version
from typing import Annotated

import typer

EXIT_CODES_HELP = """\b
Exit codes:
  0  ok
  1  data error: a missing or malformed file, values that cannot be used
  2  usage error: a bad option value, a malformed config file
  3  check failed (surgcalib check: an arm needs recalibrating)"""

app = typer.Typer(
    name="surgcalib",
    help="""Markerless hand-eye calibration of the da Vinci (dVRK) from endoscope video and kinematics.

Every command reads the data root DATA (SurgPose layout: DATA/000000/, DATA/000001/, ...), picks
trajectories with --video N or --videos 1-4,7 and frames with --frames start:stop:step, and writes to
--out. A --masks root is laid out as DATA (MASKS/<video:06d>/masks_left/frameN.png): what detect and
segment write with --out.""",
    epilog=EXIT_CODES_HELP,
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _print_version(value: bool) -> None:
    """``--version``: the installed package's version (its metadata), then exit."""
    if not value:
        return
    try:
        typer.echo(f"surgcalib {package_version('surgcalib')}")
    except PackageNotFoundError:
        typer.echo("surgcalib: no package metadata (not installed; run `pip install -e .`)")
    raise typer.Exit()


@app.callback()
def _root(version: Annotated[bool, typer.Option(
        "--version", callback=_print_version, is_eager=True, help="Print the version and exit.")] = False) -> None:
    """The group of commands (registered by the modules of this package)."""


def load_commands() -> typer.Typer:
    """Import every command module of this package so that it registers itself; return the app."""
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")
    return app


def main() -> None:
    """Console entry point."""
    load_commands()()
