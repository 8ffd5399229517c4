"""Lag estimation recovers the lag the twin injected; the lag file round-trips through the loader and CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from surgcalib.cli import app, load_commands
from surgcalib.data import load_recording
from surgcalib.data.lag import estimate_lag
from surgcalib.data.lag_file import LAG_FILE_NAME, read_lag_file
from surgcalib.errors import DataError

LAG = 5
#: a realistic-noise twin (seed 5, 90 frames, lag -4) on which a search of ±90 with overlaps down to 12
#: frames answered +77 for PSM1
TWIN90 = {"frames": 90, "size": (320, 256), "lag": -4, "seed": 5}


@pytest.fixture(scope="module")
def twin90(tmp_path_factory):
    from surgcalib.data.synth import write_twin

    root = tmp_path_factory.mktemp("twin_lag90")
    write_twin(root, videos=[0], images=False, progress=False, **TWIN90)
    return root


def _check(est, lag):
    """A confident estimate is the lag; any estimate is within one frame of it (the twin's kinematic
    errors can move the curve's minimum by most of a frame, which the estimate then reports)."""
    assert est.confident == (est.reason == "")
    assert est.lag == lag if est.confident else abs(est.lag - lag) <= 1, (est.arm, est.lag, est.reason)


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
            assert est.lag == LAG, (arm, est.lag, est.margin)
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
    assert "PSM1: lag +" in r.output and "margin over" in r.output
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
    with pytest.raises(DataError, match="only 10 frames have labels of the arm"):
        estimate_lag(rec, "PSM3")


def test_monocular_labels_suffice(twin_lagged):
    """Without right labels the per-lag fit starts from SQPnP instead of stereo Kabsch."""
    rec = load_recording(twin_lagged, 0, size=None, lag=0)
    rec.kp_right[:] = np.nan
    ests = [estimate_lag(rec, arm, max_lag=12) for arm in rec.arms]
    assert all(abs(e.lag - LAG) <= 1 for e in ests), [(e.arm, e.lag) for e in ests]
    assert any(e.confident and e.lag == LAG for e in ests)
    assert all(np.isnan(e.residual_mm).all() for e in ests)  # no stereo: no 3D residual


def test_default_search_needs_overlap_and_finds_the_lag(twin90):
    rec = load_recording(twin90, 0, size=None, lag=0)
    ests = [estimate_lag(rec, arm) for arm in rec.arms]  # max_lag 90 requested
    for est in ests:
        assert est.min_overlap == 54 and est.searched == (-36, 36) and est.clamped
        assert np.isnan(est.score_px[np.abs(est.lags) > 36]).all()
        _check(est, TWIN90["lag"])


def test_short_recording_is_not_confident(twin90):
    rec = load_recording(twin90, 0, size=None, lag=0)
    rec.kp_left[25:] = np.nan
    est = estimate_lag(rec, "PSM3")
    assert not est.confident and "only 25 labelled frames" in est.reason


def test_motionless_recording_is_not_confident(twin90):
    rec = load_recording(twin90, 0, size=None, lag=0)
    n = int(np.argmax(np.isfinite(rec.kp_left[:, :7]).all(-1).sum(-1)))  # PSM1's best-labelled frame
    for arm in rec.arms:
        for raw in (rec.raw_joints, rec.raw_jaw, rec.raw_cp):
            raw[arm][:] = raw[arm][n + TWIN90["lag"]]
    rec.kp_left[:] = rec.kp_left[n]
    rec.kp_right[:] = rec.kp_right[n]
    est = estimate_lag(rec, "PSM1", max_lag=20)
    assert not est.confident and est.margin < 1.0, (est.margin, est.reason)


def _half_sample_later(rec, arm):
    """Replace the arm's kinematics by their midpoints between consecutive samples (the last repeated):
    the images then lie half a frame between two lags, and no integer lag is exact."""
    for raw in (rec.raw_joints, rec.raw_jaw):
        raw[arm][:-1] = 0.5 * (raw[arm][:-1] + raw[arm][1:])
    cp = rec.raw_cp[arm]
    mid = 0.5 * (cp[:-1] + cp[1:])
    u, _, vt = np.linalg.svd(mid[:, :3, :3])
    mid[:, :3, :3] = u @ vt
    cp[:-1] = mid


def test_minimum_between_two_frames_is_not_confident(twin_lagged):
    """The curve's minimum is at LAG - 0.5: on noise-free labels either neighbour fits far better than
    any other lag, and only the minimum's interval says that neither is exact."""
    rec = load_recording(twin_lagged, 0, size=None, lag=0)
    for arm in rec.arms:
        _half_sample_later(rec, arm)
        est = estimate_lag(rec, arm, max_lag=15)
        assert est.lag in (LAG - 1, LAG) and abs(est.offset) > 0.3, (arm, est.lag, est.offset)
        assert not est.confident and "between two frames" in est.reason, (arm, est.reason)


def test_dot_pair_labels_swapped(twin90, tmp_path):
    """A labeller who calls either dot of a pair by the first id (e.g. the one facing the camera)."""
    import shutil

    root = tmp_path / "swapped"
    shutil.copytree(twin90, root)
    path = root / "000000" / "keypoints_left.yaml"
    labels = yaml.safe_load(path.read_text())
    rng = np.random.default_rng(0)
    pairs = [(1, 7), (2, 6), (8, 14), (9, 13)]
    swapped = 0
    for points in labels.values():
        if rng.random() < 0.5:
            for a, b in pairs:
                pa, pb = points.get(a), points.get(b)
                points[a], points[b] = pb, pa
                swapped += pa is not None or pb is not None
    assert swapped > 50
    path.write_text(yaml.safe_dump(labels))
    rec = load_recording(root, 0, size=None, lag=0)
    ests = [estimate_lag(rec, arm) for arm in rec.arms]
    for est in ests:
        _check(est, TWIN90["lag"])


def test_periodic_motion_is_not_confident(twin_lagged):
    """Motion that repeats every 20 frames fits lags 20 frames apart equally well: the margin over the
    candidates further away finds the other minimum."""
    period = 20
    rec = load_recording(twin_lagged, 0, size=None, lag=0)
    n = np.arange(rec.n_frames)
    rec.kp_left[:] = rec.kp_left[n % period]
    rec.kp_right[:] = rec.kp_right[n % period]
    k = np.arange(len(rec.raw_cp["PSM1"]))
    source = (k - LAG) % period + LAG
    for raw in (rec.raw_joints, rec.raw_jaw, rec.raw_cp):
        raw["PSM1"][:] = raw["PSM1"][source]
    est = estimate_lag(rec, "PSM1", max_lag=20)
    assert est.lag % period == LAG % period and not est.confident, (est.lag, est.reason)
    assert est.runner_up % period == LAG % period and est.margin < est.threshold, (est.runner_up, est.margin)


def test_far_candidates_that_are_no_contenders_leave_the_estimate_confident():
    """Every candidate two or more frames away fitting REFIT_RATIO times worse (margin +inf) is the clearest
    case; only a comparison that could not be made (NaN) withholds confidence."""
    from surgcalib.data.lag import Margin, Vertex, _verdict

    good = Vertex(0.05, 0.01, 8)
    assert _verdict(-1, -79, Margin(float("inf"), 0), good, 200, (-79, 83)) == ""
    assert "could not be compared" in _verdict(-1, -79, Margin(float("nan"), 0), good, 200, (-79, 83))
    assert "fits about as well" in _verdict(-1, 5, Margin(2.0, 8), good, 200, (-79, 83))


def test_gaps_in_the_kinematics_pair_no_frame(twin_lagged, tmp_path):
    """Kinematics samples written as null (a recorder's missed messages) are left out of every candidate's
    pairing; the lag is still found."""
    import shutil

    root = tmp_path / "gaps"
    shutil.copytree(twin_lagged, root)
    path = root / "000000" / "api_jp_data.yaml"
    jp = yaml.safe_load(path.read_text())
    for k in (10, 11, 12, 30):
        jp[str(k) if str(k) in jp else k]["PSM1"] = None
    path.write_text(yaml.safe_dump(jp))
    rec = load_recording(root, 0, size=None, lag=0)
    assert not rec.valid["PSM1"][[10, 11, 12, 30]].any()
    est = estimate_lag(rec, "PSM1", max_lag=20)
    assert abs(est.lag - LAG) <= 1 and np.isfinite(est.score_px[est.lags == LAG][0])
    assert est.lag == LAG or not est.confident
