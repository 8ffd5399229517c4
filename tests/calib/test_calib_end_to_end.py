"""End to end on the twin fixture with a shrunken config: beats the naive transform, near the truth,
and a killed run resumes from its checkpoint to the same answer."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import surgcalib.calib.pipeline as pipeline
import surgcalib.calib.stages as stages
from surgcalib.calib.config import CalibConfig
from surgcalib.calib.run import run_calibration
from surgcalib.data import load_recording, read_calibration
from surgcalib.errors import DataError
from surgcalib.kinematics import PSM

SMALL = {"render_size": [160, 128], "threads": 1, "model": {"n_gaussians": 1000},
         "phase1": {"epochs": 2, "steps": 2}, "phase2": {"max_iters": 3, "patience": 2},
         "optim": {"batch_size": 12}, "handeye": {"select": True}}
"""Shrunken config: small renders, few iterations."""


def small(**top) -> CalibConfig:
    return CalibConfig(**top).updated(SMALL, "SMALL")


def _true_pivots(root, arm):
    gt = json.loads((root / "000000" / "ground_truth.json").read_text())["arms"][arm]
    q = torch.tensor(gt["frames"]["joints"])
    jaw = torch.tensor(gt["frames"]["jaw"])
    T = torch.tensor(gt["T_cam_rcm"]) @ PSM.classic_lnd().forward(q, jaw).T_rcm_tip
    return T[:, :3, 3].numpy()


@pytest.fixture(scope="module")
def run(twin_recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("calib_e2e")
    res = run_calibration(twin_recording, 0, out, config=small(), size=(320, 256),
                          frames="0:24:2", plots=True)
    return out, res


def test_end_to_end_beats_naive_and_is_near_truth(twin_recording, run):
    out, res = run
    cal = read_calibration(out / "calibration.json")
    rec = load_recording(twin_recording, 0, size=(320, 256))
    # PSM3's tips are occluded on most frames of this short fixture: it may fail, but then says why
    assert "PSM1" in res.result.arms
    for arm, why in res.result.failed.items():
        assert arm == "PSM3" and arm in why and arm not in cal.arms
    for arm in res.result.arms:
        true = _true_pivots(twin_recording, arm)
        rep = rec.cp[arm][:, :3, 3]
        T = cal.arms[arm].T_cam_base
        err = np.linalg.norm(rep @ T[:3, :3].T + T[:3, 3] - true, axis=1)
        naive = np.linalg.norm(rep - true, axis=1)
        assert err.mean() < 0.5 * naive.mean(), (arm, err.mean(), naive.mean())
        assert err.mean() < 0.015, (arm, err.mean())  # generous: the twin's floor is a few mm
        np.testing.assert_allclose(cal.arms[arm].dvrk_base_frame, np.diag([-1, -1, 1, 1.0]) @ T)
        r = res.result.arms[arm]
        assert r.renders > 0 and set(r.rcm) >= {"init", "phase1", "phase2"}
        turned = r.init_summary["shaft_from_mask"]  # the init's shafts were turned onto the masks' (a little)
        assert turned["frames"] > 0 and turned["median_turn_deg"] < 5.0, turned
    diag = out / "diagnostics"
    for name in ("summary.json", "config.json", "frames_PSM1.csv", "trajectory_PSM1.png", "rcm_PSM1.png",
                 "overlay_PSM1.png"):
        assert (diag / name).is_file(), name
    assert "labels" in json.loads((diag / "summary.json").read_text())["keypoints"]
    snippet = json.loads((out / "dvrk_base_frame_PSM1.json").read_text())
    assert np.asarray(snippet["base-frame"]["transform"]).shape == (4, 4)


def test_killed_run_resumes_to_the_same_result(twin_recording, run, tmp_path, monkeypatch):
    _, full = run
    cfg = small()

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(stages, "run_phase2", killed)
    with pytest.raises(KeyboardInterrupt):
        run_calibration(twin_recording, 0, tmp_path, arms=["PSM1"], config=cfg, size=(320, 256),
                        frames="0:24:2", plots=False)
    state = torch.load(tmp_path / "checkpoint" / "PSM1.pt", weights_only=False)["state"]
    assert state.done == ["init", "phase1"] and state.epoch == cfg.phase1.epochs
    monkeypatch.undo()
    res = run_calibration(twin_recording, 0, tmp_path, arms=["PSM1"], config=cfg, size=(320, 256),
                          frames="0:24:2", plots=False, resume=True)
    np.testing.assert_allclose(res.result.arms["PSM1"].T_cam_base, full.result.arms["PSM1"].T_cam_base,
                               atol=1e-6)


@pytest.mark.parametrize("init", ["pnp", "kinematic"])
def test_keypoint_baseline_with_either_initialisation(twin_recording, init):
    rec = load_recording(twin_recording, 0, size=(320, 256), undistort=True)
    res = pipeline.calibrate(rec, CalibConfig(method="pnp-kabsch").updated({"init": {"method": init}}), arms=["PSM1"])
    r = res.arms["PSM1"]
    true = _true_pivots(twin_recording, "PSM1")
    rep = rec.cp["PSM1"][:, :3, 3]
    err = np.linalg.norm(rep @ r.T_cam_base[:3, :3].T + r.T_cam_base[:3, 3] - true, axis=1)
    assert r.renders == 0 and err.mean() < 0.5 * np.linalg.norm(rep - true, axis=1).mean()
    assert err.mean() < 0.015


def test_per_frame_pnp_from_the_jaw_tips_alone_says_what_it_needs(twin_recording):
    """Detections written with ``detect``'s default (the tips only) cannot seed per-frame PnP: the error
    says how many points it needs and how to get them."""
    rec = load_recording(twin_recording, 0, size=(320, 256), undistort=True)
    tips_only = np.full_like(rec.kp_left, np.nan)
    tips_only[:, [3, 4, 10, 11]] = rec.kp_left[:, [3, 4, 10, 11]]
    with pytest.raises(DataError, match=r"too few keypoints.*needs 4 of the arm's keypoints.*--ids all"):
        pipeline.calibrate(rec, CalibConfig(method="pnp-kabsch").updated({"init": {"method": "pnp"}}), arms=["PSM1"], kp_left=tips_only)


def test_a_failed_refinement_falls_back_to_the_keypoint_baseline(twin_recording, monkeypatch):
    """When the refined poses are wrong (here: moved 6 mm sideways after phase 2), the held-out
    comparison returns the keypoint-only estimate and says so; with the rule off it would not."""
    real_final = stages.stage_final

    def corrupted_final(ctx, st):
        real_final(ctx, st)
        st.pivots["phase2"] = st.pivots["phase2"] + np.array([0.006, 0.0, 0.0])

    monkeypatch.setattr(stages, "stage_final", corrupted_final)
    rec = load_recording(twin_recording, 0, size=(320, 256), undistort=True)
    res = pipeline.calibrate(rec, small(), arms=["PSM1"], frames="0:24:2")
    r = res.arms["PSM1"]
    assert r.selection["returned"] == "pnp-kabsch", r.selection
    base = pipeline.calibrate(rec, CalibConfig(method="pnp-kabsch"), arms=["PSM1"], frames="0:24:2").arms["PSM1"]
    off = pipeline.calibrate(rec, small().updated({"handeye": {"select": False}}), arms=["PSM1"],
                             frames="0:24:2").arms["PSM1"]

    def moved(a, b):  # largest distance (m) between the workspace points a and b map to
        p = r.p_base[np.isfinite(r.p_base).all(1)]
        return float(np.linalg.norm((p @ a[:3, :3].T + a[:3, 3]) - (p @ b[:3, :3].T + b[:3, 3]), axis=1).max())

    assert moved(r.T_cam_base, base.T_cam_base) < 0.003  # the baseline's pivots (fitted with the frame axes)
    assert not off.selection and moved(off.T_cam_base, base.T_cam_base) > 0.005


def test_a_failed_kinematic_initialisation_falls_back_to_per_frame_pnp(twin_recording, monkeypatch):
    import surgcalib.calib.kinematic_init as kinematic_init

    def fails(*args, **kwargs):
        raise DataError("global PnP: RANSAC found no pose")

    monkeypatch.setattr(kinematic_init, "kinematic_init", fails)
    rec = load_recording(twin_recording, 0, size=(320, 256), undistort=True)
    res = pipeline.calibrate(rec, small().updated({"handeye": {"select": False}}), arms=["PSM1"], frames="0:24:2")
    r = res.arms["PSM1"]
    assert "RANSAC found no pose" in r.init_summary["init_fallback"] and r.used.sum() >= 3
    assert "init_fallback" in res.to_calibration().arms["PSM1"].extra
