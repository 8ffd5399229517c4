"""The ``surgcalib`` command: one Typer app, one small module per subcommand.

Every module in this package (other than this one) registers its command(s) on :data:`app` when
imported; :func:`main` imports them all. Commands parse options and call the library; they compute
nothing themselves.
"""

from __future__ import annotations

import importlib
import pkgutil

import typer

app = typer.Typer(
    name="surgcalib",
    help="Markerless hand-eye calibration of the da Vinci (dVRK) from endoscope video and kinematics.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """surgcalib: camera-to-arm calibration without markers (SurgCalib method)."""


def load_commands() -> typer.Typer:
    """Import every command module of this package so that it registers itself; return the app."""
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")
    return app


def main() -> None:
    """Console entry point."""
    load_commands()()
