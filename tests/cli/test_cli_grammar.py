"""One grammar across commands, the exit codes, a light ``surgcalib.cli`` and help rendered literally."""

from __future__ import annotations

import errno
import subprocess
import sys
from typing import get_args

import pytest
import typer
from typer.testing import CliRunner

from surgcalib.cli import load_commands
from surgcalib.cli._errors import reported_errors
from surgcalib.errors import ConfigError, DataError, ShapeError, SurgcalibError

runner = CliRunner()


def _leaves(group, prefix: str = ""):
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from _leaves(cmd, f"{prefix}{name} ")
        else:
            yield f"{prefix}{name}", cmd


def _commands() -> dict:
    return dict(_leaves(typer.main.get_command(load_commands())))


def test_every_command_speaks_one_grammar():
    cmds = _commands()
    assert {"calibrate", "evaluate", "detect", "segment", "train-perception", "model fit", "synth", "lag",
            "check"} <= set(cmds)
    for name, cmd in cmds.items():
        params = {p.name: p for p in cmd.params}
        positional = [p.name for p in cmd.params if p.param_type_name == "argument"]
        assert positional in ([], ["data"]), (name, positional)
        assert "video" not in params or params["video"].required, name
        assert "videos" not in params or params["videos"].required or name == "synth", name
        assert "masks" not in params or "MASKS/<video:06d>/masks_left/" in params["masks"].help, name
        if "out" in params and name not in ("lag", "check"):  # they print their result; --out also writes it
            assert params["out"].required, name
        if name not in ("fk", "lag"):
            assert "out" in params, name


def test_frames_is_a_slice_everywhere():
    for name, cmd in _commands().items():
        frames = {p.name: p for p in cmd.params}.get("frames")
        if frames is not None:
            assert "start:stop:step" in frames.help, name


def test_synth_choices_are_the_twins():
    from surgcalib.cli.synth import Dots, Level, Markers
    from surgcalib.data.synth.errors import LEVELS
    from surgcalib.data.synth.world import VARY_LEVELS
    from surgcalib.data.synth.writer import DOTS, MARKERS

    assert get_args(Level) == LEVELS == VARY_LEVELS
    assert get_args(Dots) == DOTS and get_args(Markers) == MARKERS


def test_help_lists_exit_codes_and_keeps_brackets():
    r = runner.invoke(load_commands(), ["--help"])
    assert r.exit_code == 0
    assert "Exit codes:" in r.output and "2  usage error" in r.output and "3  check failed" in r.output
    r = runner.invoke(load_commands(), ["calibrate", "--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0 and "surgcalib[cuda]" in r.output


def test_importing_the_cli_loads_no_heavy_module():
    code = ("import sys\n"
            "from surgcalib.cli import load_commands\n"
            "load_commands()\n"
            "heavy = sorted(m for m in ('torch', 'numba', 'cv2') if m in sys.modules)\n"
            "assert not heavy, heavy\n")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("exc, code", [(DataError("x.yaml: bad"), 1), (ShapeError("shape"), 1),
                                       (SurgcalibError("values"), 1), (ConfigError("cfg.yaml: key"), 2),
                                       (FileNotFoundError(errno.ENOENT, "No such file", "x.mp4"), 1)])
def test_reported_errors_maps_exceptions_to_codes(exc, code, capsys):
    with pytest.raises(typer.Exit) as info, reported_errors():
        raise exc
    assert info.value.exit_code == code
    assert capsys.readouterr().err.startswith("error: ")


def test_reported_errors_lets_usage_errors_through():
    with pytest.raises(typer.BadParameter), reported_errors():
        raise typer.BadParameter("--size")


def test_commands_exit_with_the_documented_codes(tmp_path):
    app = load_commands()
    r = runner.invoke(app, ["calibrate", str(tmp_path), "--video", "3", "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "trajectory folder not found" in r.output
    r = runner.invoke(app, ["calibrate", str(tmp_path), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "--video" in r.output
    r = runner.invoke(app, ["calibrate", str(tmp_path), "--video", "3", "--out", str(tmp_path / "o"),
                            "--frames", "0:10:0"])
    assert r.exit_code == 2 and "--frames" in r.output
    bad = tmp_path / "cfg.yaml"
    bad.write_text("phase1: {epochs: -1}\n")
    r = runner.invoke(app, ["calibrate", str(tmp_path), "--video", "0", "--out", str(tmp_path / "o"),
                            "--config", str(bad)])
    assert r.exit_code == 2 and "cfg.yaml" in r.output
    r = runner.invoke(app, ["evaluate", str(tmp_path), "-c", str(tmp_path / "none.json"), "--videos", "1-x",
                            "--out", str(tmp_path / "r")])
    assert r.exit_code == 2 and "--videos" in r.output
    r = runner.invoke(app, ["model", "fit", str(tmp_path), "--video", "0", "--out", str(tmp_path / "m.ply")])
    assert r.exit_code == 1 and "trajectory folder not found" in r.output
