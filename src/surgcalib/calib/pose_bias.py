"""How an arm's mean signed residual depends on where the instrument is, so that ``check`` can tell a
changed ``T_cam_base`` from a new set of poses.

Under a right calibration the signed residual of a frame (:mod:`surgcalib.calib.reprojection`) is the
image effect of the kinematics' own error at that pose (joint offsets, cable stretch), which changes
smoothly with the pose. Its mean over a new recording therefore moves with the new recording's poses, by
up to ten of its standard errors on the twin, and a test of the raw mean must allow for that. A changed
``T_cam_base`` adds its own effect on top of the kinematics' one.

The **pose model** removes the kinematics' part: on the calibration's own frames, per residual component,
a least-squares line in the **pose feature** (the reported jaw-tip midpoint in the arm's frame, m; with
the centre and spread of the calibration frames' features), fitted on values clipped as
:func:`~surgcalib.calib.reprojection.bias` clips them. A new recording's residuals minus the model's
prediction at its poses have the calibration's mean when the calibration holds, whatever the poses.

The prediction itself is uncertain, and more so the further the new poses lie from the calibration's: the
coefficients' covariance is a jackknife over the same blocks of consecutive frames that the standard error
of a mean uses (neighbouring frames' residuals are alike), and :func:`pose_shift` adds the prediction's
variance at the new recording's mean feature to the two means' standard errors. A new recording far
outside the calibration's workspace so gets a wide standard error rather than a false alarm.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from surgcalib.kinematics.tips import predict_tips

#: what the pose feature is, for ``calibration.json``
FEATURE = "reported jaw-tip midpoint in the arm's base frame (m)"
#: blocks (of the bias's ``block_frames``) a pose model needs: its jackknife leaves one out at a time
MIN_BLOCKS = 5
#: the smallest spread of a feature (m) a model divides by
MIN_SPREAD_M = 1e-4


def tip_midpoints(cp: np.ndarray, jaw: np.ndarray | None, valid: np.ndarray) -> np.ndarray:
    """``[N, 3]`` the pose feature (:data:`FEATURE`) of each frame, NaN where the kinematics are not paired."""
    mid = predict_tips(np.eye(4), np.nan_to_num(cp), jaw).mean(axis=1)
    mid[~np.asarray(valid, bool)] = np.nan
    return mid


def _design(model: dict[str, Any], pose: np.ndarray) -> np.ndarray:
    z = (pose - np.asarray(model["center_m"])) / np.asarray(model["scale_m"])
    return np.c_[np.ones(len(pose)), z]


def fit_pose_model(pose: np.ndarray, values: np.ndarray, block: int) -> dict[str, Any] | None:
    """The pose model of one component (module docstring) from per-frame ``pose [N, 3]`` and clipped
    ``values [N]`` (NaN: none), or None with fewer than :data:`MIN_BLOCKS` blocks of ``block`` frames.

    Returns ``{center_m, scale_m, coef_px, cov_px2, n_blocks}``: the features' centre and spread, the
    line's intercept and slopes (px per spread), and their ``[4, 4]`` jackknife covariance (px²)."""
    pose, values = np.asarray(pose, np.float64), np.asarray(values, np.float64)
    ok = np.isfinite(pose).all(axis=1) & np.isfinite(values)
    f = np.flatnonzero(ok)
    ids = f // block
    blocks = np.unique(ids)
    if len(blocks) < MIN_BLOCKS:
        return None
    model: dict[str, Any] = {"center_m": pose[f].mean(axis=0).tolist(),
                             "scale_m": np.maximum(pose[f].std(axis=0), MIN_SPREAD_M).tolist()}
    A, y = _design(model, pose[f]), values[f]
    coef = np.linalg.lstsq(A, y, rcond=None)[0]
    loo = np.array([np.linalg.lstsq(A[ids != b], y[ids != b], rcond=None)[0] for b in blocks])
    d = loo - loo.mean(axis=0)
    n = len(blocks)
    model.update(coef_px=coef.tolist(), cov_px2=((n - 1) / n * d.T @ d).tolist(), n_blocks=n)
    return model


def predicted_px(model: dict[str, Any], pose: np.ndarray) -> np.ndarray:
    """``[N]`` the component the model predicts at ``pose [N, 3]`` (NaN where the pose is)."""
    return _design(model, np.asarray(pose, np.float64)) @ np.asarray(model["coef_px"])


def prediction_se_px(model: dict[str, Any], pose: np.ndarray) -> float:
    """The standard error (px) of the model's prediction at the mean of the finite rows of ``pose``."""
    p = np.asarray(pose, np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    x = _design(model, p.mean(axis=0, keepdims=True))[0]
    return float(np.sqrt(max(x @ np.asarray(model["cov_px2"]) @ x, 0.0)))
