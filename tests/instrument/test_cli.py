"""`surgcalib model build` / `model fit` through the Typer app."""

from typer.testing import CliRunner

from surgcalib.cli import load_commands
from surgcalib.instrument import load_ply

runner = CliRunner()


def _text(res) -> str:
    """The output with the error box's borders and line wrapping removed."""
    return " ".join(res.output.replace("│", " ").split())


def test_model_build_procedural_and_meshes(tmp_path, shared_dir):
    app = load_commands()
    out = tmp_path / "lnd.ply"
    res = runner.invoke(app, ["model", "build", "--out", str(out), "--n", "1500", "--shaft-length", "60"])
    assert res.exit_code == 0, res.output
    m = load_ply(out)
    assert m.n == 1500 and m.metadata["builder"] == "procedural"
    assert m.means[m.part_mask("shaft"), 2].min() > -0.0601
    out2 = tmp_path / "dvrk.ply"
    res = runner.invoke(app, ["model", "build", "--out", str(out2), "--n", "1500",
                              "--from-meshes", str(shared_dir / "dvrk" / "meshes")])
    assert res.exit_code == 0, res.output
    assert load_ply(out2).metadata["builder"] == "meshes"


def test_model_build_and_fit_report_bad_input(tmp_path):
    app = load_commands()
    res = runner.invoke(app, ["model", "build", "--out", str(tmp_path / "x.ply"), "--from-meshes", str(tmp_path / "none")])
    assert res.exit_code != 0 and "mesh folder not found" in _text(res)
    res = runner.invoke(app, ["model", "fit", str(tmp_path), "--video", "0", "--out", str(tmp_path / "y.ply"), "--poses", "kinematics"])
    assert res.exit_code != 0 and "--calibration" in _text(res)
    res = runner.invoke(app, ["model", "fit", str(tmp_path), "--video", "0", "--out", str(tmp_path / "y.ply")])
    assert res.exit_code != 0 and "trajectory folder not found" in _text(res)
