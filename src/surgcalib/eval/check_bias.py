"""``check``'s bias tests: has a new recording's mean signed residual moved from the calibration's own?

A changed ``T_cam_base`` moves every frame's residual the same way, which the per-frame error's spread
hides but the mean shows. Per component (:data:`~surgcalib.calib.reprojection.TESTED`):

- **bias**: the mean signed residual (observed minus predicted tip, px) of the left view's x and y and,
  where both the calibration video and the new recording are stereo, of the disparity (left minus right
  residual in x: a shift of ``T_cam_base`` along the viewing ray barely moves the left image but changes
  the disparity), each against the calibration's own mean; the shift is scaled by the two videos'
  standard errors of the mean (blocks of consecutive frames, :func:`surgcalib.calib.reprojection.bias`)
  and flagged beyond :data:`BIAS_Z` (per component);
- **pose-corrected bias**: the left view's mean also moves with the new recording's poses (the
  kinematics' errors depend on the pose), so its raw limit is wide. Where the band has a pose model
  (:mod:`surgcalib.calib.pose_bias`: how the calibration video's residuals change with the pose), the
  left x and y residuals minus what the model predicts at the new poses are tested too, with a standard
  error that holds the prediction's (components ``left_x_pose``, ``left_y_pose``). A raw left offset
  that the model explains (:func:`explains`) is not flagged;
- **joint bias**: a change of ``T_cam_base`` can move each component by less than its own limit. The
  components whose standard errors hold what moves them under a right calibration (:data:`JOINT`: the
  left view's after the pose model, the disparity) are also tested together: their squared z's add up
  to a chi-square with one degree per component, flagged beyond its ``1 -`` :data:`JOINT_ALPHA` quantile
  (:func:`joint_shift`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.stats import chi2

from surgcalib.calib.reprojection import (
    POSED,
    TESTED,
    bias,
    bias_shift,
    pose_bias_shift,
)

#: standard errors a mean signed residual may lie from the calibration's own before it is flagged, per
#: component. The left view's mean also moves with the new video's poses (the kinematics' pose-dependent
#: errors do not average out over a different set of poses: up to 9.8 standard errors for a right
#: calibration on the choosing seeds), the disparity's barely (those errors move both views alike: at most
#: 1.9), so the disparity's limit is that of a calibrated z (0.3 % false alarms) and the left's above what
#: the poses alone gave. The pose-corrected left components (``*_pose``) had at most 3.3 standard errors
#: for a right calibration; their limit is 1.5 times that. Chosen on twin seeds 11-16
#: (benchmarks/results/check/, docs/decisions/0014-check-pose-corrected-bias.md).
BIAS_Z = {"left_x": 10.0, "left_y": 10.0, "disparity_x": 3.0, "left_x_pose": 5.0, "left_y_pose": 5.0}
#: a raw left offset beyond its limit is no change where the pose model is sure of a move (more than this
#: many of its prediction's standard errors) and the pose-corrected offset lies within this many standard
#: errors: the new poses explain it (:func:`explains`; docs/decisions/0014)
EXPLAINED_Z = 2.0
#: the components :func:`joint_shift` tests together: those whose standard errors hold what moves them
#: under a right calibration (the pose-dependent kinematic error: the pose model's prediction; the
#: disparity, which it barely moves), so that their squared z's add up to a chi-square
JOINT = ("left_x_pose", "left_y_pose", "disparity_x")
#: the joint test's false-alarm level. On twin seeds 11-16 a right calibration's chi-square reached 14.6
#: over 3 components, under this level's limit of 16.3 (docs/decisions/0023-check-joint-bias.md)
JOINT_ALPHA = 1e-3
#: what each tested component's offset means, for the verdict
COMPONENT_WORDS = {"left_x": "left x", "left_y": "left y",
                   "disparity_x": "disparity (a depth error along the viewing ray)",
                   "left_x_pose": "left x at these poses (beyond what the kinematics' error there explains)",
                   "left_y_pose": "left y at these poses (beyond what the kinematics' error there explains)"}


def bias_shifts(band: dict[str, Any], series: dict[str, np.ndarray],
                pose: np.ndarray | None = None) -> dict[str, dict[str, Any]]:
    """Per tested component that the band and the new recording's ``series`` both have, its
    :func:`~surgcalib.calib.reprojection.bias_shift` (block length: the band's); with the new recording's
    ``pose`` and the band's pose models, also ``<component>_pose``, its
    :func:`~surgcalib.calib.reprojection.pose_bias_shift`."""
    recorded = band.get("bias")
    if not isinstance(recorded, dict):
        return {}
    block = int(recorded.get("block_frames", 20))
    out = {}
    for k in TESTED:
        if isinstance(recorded.get(k), dict) and k in series:
            shift = bias_shift(recorded[k], bias(series[k], block))
            if shift is not None:
                out[k] = shift
    models = recorded.get("pose")
    if pose is not None and isinstance(models, dict):
        for k in POSED:
            if isinstance(models.get(k), dict) and k in series:
                shift = pose_bias_shift(models[k], pose, series[k], block)
                if shift is not None:
                    out[f"{k}_pose"] = shift
    return out


def explains(pose_shift: dict[str, Any] | None) -> bool:
    """Whether a pose-corrected component accounts for its raw offset: the model moves the mean by more
    than :data:`EXPLAINED_Z` of its own prediction's standard errors (it is sure of the move), and the
    residual after that move lies within :data:`EXPLAINED_Z` standard errors."""
    if pose_shift is None:
        return False
    sure = abs(pose_shift["predicted_shift_px"]) > EXPLAINED_Z * pose_shift["prediction_se_px"]
    return sure and abs(pose_shift["z"]) < EXPLAINED_Z


def flagged(shifts: dict[str, dict[str, Any]]) -> list[str]:
    """The components of ``shifts`` beyond their limit (:data:`BIAS_Z`), less the raw left ones whose
    pose-corrected counterpart :func:`explains` them: what the new poses alone move is no change of the
    calibration."""
    out = [k for k, s in shifts.items() if abs(s["z"]) > BIAS_Z[k]]
    return [k for k in out if not (k in POSED and explains(shifts.get(f"{k}_pose")))]


def joint_shift(shifts: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """The :data:`JOINT` components of ``shifts`` tested together: ``{components, chi2, dof, limit,
    flagged}``, the sum of their squared z's against the chi-square quantile at ``1 -`` :data:`JOINT_ALPHA`
    with one degree per component; None with fewer than two of them."""
    ks = [k for k in JOINT if k in shifts]
    if len(ks) < 2:
        return None
    q = float(sum(shifts[k]["z"] ** 2 for k in ks))
    limit = float(chi2.ppf(1.0 - JOINT_ALPHA, len(ks)))
    return {"components": ks, "chi2": q, "dof": len(ks), "limit": limit, "flagged": q > limit}


def joint_words(joint: dict[str, Any], shifts: dict[str, dict[str, Any]]) -> str:
    """The joint test of :func:`joint_shift` in words: each component's z, the chi-square and its limit."""
    each = ", ".join(f"{COMPONENT_WORDS[k].split(' (')[0]} {shifts[k]['z']:+.1f}" for k in joint["components"])
    return (f"consistent offsets together ({each} standard errors): chi-square {joint['chi2']:.1f} over "
            f"{joint['dof']} components (limit {joint['limit']:.1f})")


def bias_words(shifts: dict[str, dict[str, Any]], hit: list[str]) -> str:
    """The largest of the flagged offsets ``hit`` (:func:`flagged`) in words, else each offset in standard
    errors."""
    if not shifts:
        return ""
    if hit:
        k = max(hit, key=lambda c: abs(shifts[c]["z"]) / BIAS_Z[c])
        s = shifts[k]
        return (f"a consistent offset of {s['shift_px']:+.2f} px in {COMPONENT_WORDS[k]} against the "
                f"calibration's own mean, {abs(s['z']):.1f}x its standard error ({s['se_px']:.2f} px; "
                f"limit {BIAS_Z[k]:g}x)")
    each = ", ".join(f"{COMPONENT_WORDS[c].split(' (')[0]} {abs(v['z']):.1f}x" for c, v in shifts.items())
    text = f"no bias (mean offsets in standard errors: {each})"
    if any(k in shifts and abs(shifts[k]["z"]) > BIAS_Z[k] for k in POSED):   # beyond its limit, explained
        text += "; the left view's raw offset is what the kinematics' error at these poses predicts"
    return text
