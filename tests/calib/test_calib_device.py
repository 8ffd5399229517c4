"""``--device``: cpu renders with the CPU backends; cuda without CUDA (CI) is refused with a clear error."""

from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

from surgcalib.calib.pipeline import check_device
from surgcalib.calib.run import run_calibration
from surgcalib.cli import load_commands
from surgcalib.errors import ConfigError

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")


def test_cpu_is_accepted_and_unknown_devices_are_refused():
    check_device("cpu")
    with pytest.raises(ConfigError, match="--device must be cpu or cuda"):
        check_device("tpu")


@no_cuda
def test_cuda_without_a_gpu_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match=r"--device cuda: torch sees no CUDA device.*use --device cpu"):
        check_device("cuda")
    # refused before any data is read or any output written
    with pytest.raises(ConfigError, match="--device cuda"):
        run_calibration(tmp_path / "missing", 0, tmp_path / "out", device="cuda")
    assert not (tmp_path / "out").exists()


@no_cuda
def test_cli_device_cuda_exits_with_the_message(tmp_path):
    res = CliRunner().invoke(load_commands(), ["calibrate", str(tmp_path), "--video", "0", "--out", str(tmp_path / "o"),
                                                "--device", "cuda"])
    assert res.exit_code == 2
    assert "--device cuda" in res.output and "no CUDA device" in res.output


def test_cpu_run_renders_on_the_cpu(twin_recording, tmp_path):
    from surgcalib.calib.config import CalibConfig

    cfg = CalibConfig(render_size=(96, 80), threads=1).updated(
        {"model": {"n_gaussians": 300}, "phase1": {"epochs": 1, "steps": 1}, "phase2": {"max_iters": 1, "patience": 1}})
    res = run_calibration(twin_recording, 0, tmp_path, arms=["PSM1"], config=cfg, size=(320, 256),
                          frames="0:24:2", device="cpu", plots=False)
    r = res.result.arms["PSM1"]
    assert r.renders > 0
    assert res.calibration.is_file() and '"device": "cpu"' in res.calibration.read_text()
