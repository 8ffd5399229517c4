"""check's joint bias test: offsets each within its own limit, together beyond the chi-square limit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from surgcalib.eval.check import verdict
from surgcalib.eval.check_bias import BIAS_Z, JOINT_ALPHA, flagged, joint_shift
from surgcalib.eval.check_trend import Trend

STEADY = Trend(0.1, (-0.2, 0.4), 0.2, None, None, None, None, np.zeros(3), "steady")


def shifts(**z: float) -> dict:
    """Bias shifts of the given components with these z's (1 px standard error)."""
    return {k: {"mean_px": v, "band_mean_px": 0.0, "shift_px": v, "se_px": 1.0, "z": v, "sd_px": 3.0,
                "shift_sd": v / 3.0, "predicted_shift_px": 0.0, "prediction_se_px": 1.0} for k, v in z.items()}


def test_offsets_each_within_their_limits_are_flagged_together():
    s = shifts(left_x=4.0, left_y=3.0, disparity_x=2.5, left_x_pose=4.0, left_y_pose=3.5)
    assert all(abs(v["z"]) < BIAS_Z[k] for k, v in s.items()) and not flagged(s)
    joint = joint_shift(s)
    assert joint["components"] == ["left_x_pose", "left_y_pose", "disparity_x"] and joint["dof"] == 3
    assert joint["chi2"] == pytest.approx(4.0 ** 2 + 3.5 ** 2 + 2.5 ** 2)
    assert joint["limit"] == pytest.approx(chi2.ppf(1 - JOINT_ALPHA, 3)) and joint["flagged"]
    holds, text = verdict("PSM1", 5.0, 5.2, 200, 8.0, STEADY, s)
    assert not holds and text.startswith("recalibrate PSM1: consistent offsets together")
    assert "chi-square 34.5 over 3 components" in text


def test_small_offsets_together_hold_and_one_component_is_no_joint_test():
    s = shifts(left_x=2.0, left_y=1.0, disparity_x=1.0, left_x_pose=2.0, left_y_pose=2.0)
    assert not joint_shift(s)["flagged"]
    holds, text = verdict("PSM1", 5.0, 5.2, 200, 8.0, STEADY, s)
    assert holds and "no bias" in text
    # a left-only band without a pose model has no component of the joint test: the raw tests alone
    assert joint_shift(shifts(left_x=4.0, left_y=4.0)) is None
    assert joint_shift(shifts(left_x_pose=4.0, left_y_pose=4.0))["dof"] == 2
