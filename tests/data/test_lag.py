"""Lag estimation recovers the lag the twin injected; the lag file round-trips through the loader and CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from surgcalib.cli import app, load_commands
from surgcalib.data import load_recording
from surgcalib.data.lag import estimate_lag
from surgcalib.data.lag_file import LAG_FILE_NAME, read_lag_file
from surgcalib.errors import DataError

LAG = 5


@pytest.fixture(scope="module")
def twin_lagged(tmp_path_factory):
    """A small noise-free twin with ``--lag 5``: 60 frames at 160x128 (labels only matter here)."""
    from surgcalib.data.synth import write_twin

    root = tmp_path_factory.mktemp("twin_lag")
    write_twin(root, videos=[0], frames=60, size=(160, 128), seed=0, noise="none", lag=LAG, progress=False)
    return root


def test_recovers_injected_lag(twin_lagged):
    rec = load_recording(twin_lagged, 0, size=None, lag=0)
    gt = json.loads((rec.folder / "ground_truth.json").read_text())
    assert gt["lag"] == LAG
    confident = 0
    for arm in rec.arms:
        est = estimate_lag(rec, arm, max_lag=20)
        # an arm that barely moves in 2 s gives a flat curve: within one frame, and flagged as such;
        # a confident estimate must be exact
        assert abs(est.lag - LAG) <= 1, (arm, est.lag, est.score_px)
        if est.confident:
            confident += 1
            assert est.lag == LAG, (arm, est.lag, est.sharpness)
            best = est.score_px[est.lags == LAG][0]
            assert best < 0.7 * np.nanmin(est.score_px[np.abs(est.lags - LAG) >= 4])
    assert confident >= 1
    # independent of the lag the recording was loaded with
    shifted = load_recording(twin_lagged, 0, size=None, lag=3)
    assert estimate_lag(shifted, "PSM1", max_lag=20).lag == LAG


def test_lag_cli_writes_a_file_the_loader_applies(twin_lagged):
    load_commands()
    r = CliRunner().invoke(app, ["lag", str(twin_lagged), "--video", "0", "--max-lag", "15", "--write"])
    assert r.exit_code == 0, r.output
    assert "PSM1: lag +" in r.output and "sharpness" in r.output
    path = twin_lagged / "000000" / LAG_FILE_NAME
    lags = read_lag_file(path)
    assert set(lags) == {"PSM1", "PSM3"} and all(abs(v - LAG) <= 1 for v in lags.values())
    rec = load_recording(twin_lagged, 0, size=None)
    assert rec.lag == lags and rec.report.lag_source == str(path)
    assert rec.valid["PSM1"].sum() == 60 - lags["PSM1"]
    path.unlink()


def test_too_few_labels_is_an_error(twin_lagged):
    rec = load_recording(twin_lagged, 0, size=None, lag=0)
    rec.kp_left[10:] = np.nan
    with pytest.raises(DataError, match="only 10 frames have the pivot or both tips labelled"):
        estimate_lag(rec, "PSM3")


def test_monocular_labels_suffice(twin_lagged):
    """Without right labels the per-lag fit starts from SQPnP instead of stereo Kabsch."""
    rec = load_recording(twin_lagged, 0, size=None, lag=0)
    rec.kp_right[:] = np.nan
    ests = [estimate_lag(rec, arm, max_lag=12) for arm in rec.arms]
    assert all(abs(e.lag - LAG) <= 1 for e in ests), [(e.arm, e.lag) for e in ests]
    assert any(e.confident and e.lag == LAG for e in ests)
    assert all(np.isnan(e.residual_mm).all() for e in ests)  # no stereo: no 3D residual
