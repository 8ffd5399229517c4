"""Per-frame reprojection error of an arm's kinematics under a ``T_cam_base``, and its distribution.

The one measure that ``calibrate`` records as a calibration's own band (``calibration.json``
``arms.<ARM>.reprojection``) and that ``surgcalib check`` measures on a new recording, so the two are
comparable: per image frame, the reported pose and jaw angle give the two jaw tips
(:func:`~surgcalib.kinematics.tips.predict_tips`), ``T_cam_base`` maps them into the left camera (and,
for the right view, the stereo extrinsics ``X_right = R X_left + T`` into the right one), the recording's
camera projects them, and each observed tip (labels or detections, working pixels) is matched to a
predicted one order-free (the tip ids of another labeller or detector may be swapped). Per frame and view:

- the **error**: the mean distance over the observed tips (px at the working size);
- the **signed residual**: the mean of observed minus matched predicted tip, ``(x, y)`` px. With both
  tips observed it is the offset of the tips' midpoint, which needs no matching.

A frame with neither tip observed, without paired kinematics, or with a tip behind the camera has neither
(NaN). The signed residual is what shows a consistent bias: a shift of ``T_cam_base`` moves every frame's
residual the same way, where the error's spread hides it. Along the viewing ray a shift barely moves the
left image, but changes the disparity: the left minus the right residual (``disparity_x``).

:func:`bias` summarises a residual series by its mean and a standard error from block means
(:data:`BLOCK_FRAMES` consecutive frames each), because the kinematics' pose-dependent errors make
neighbouring frames' residuals alike: the spread of independent frames would understate the error of
the mean. The values are first clipped to :data:`CLIP_MADS` robust standard deviations (MAD) about their
median, so that one mislabelled or misdetected tip does not move the mean.

The left view's mean also moves with the poses a recording covers, because the kinematics' errors depend
on the pose. For :data:`POSED` components the band also records a pose model
(:mod:`surgcalib.calib.pose_bias`) and :func:`pose_bias_shift` compares a new recording's residuals with
what that model predicts at its poses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from surgcalib.calib.pose_bias import (
    FEATURE,
    fit_pose_model,
    predicted_px,
    prediction_se_px,
    tip_midpoints,
)
from surgcalib.calib.sources import right_keypoints
from surgcalib.data.surgpose import TIP_IDS
from surgcalib.kinematics.tips import predict_tips

#: quantiles a band records (``p50``, ``p75``, ``p90``, ``p95``)
BAND_QUANTILES = (50, 75, 90, 95)
#: consecutive recording frames per block of the standard error of a mean residual
BLOCK_FRAMES = 20
#: robust standard deviations (1.4826 MAD) about the median a residual is clipped to before averaging
CLIP_MADS = 3.0
#: blocks a standard error needs (fewer: None)
MIN_BLOCKS = 3
#: the signed-residual components a band records: per view x / y, and left minus right
COMPONENTS = ("left_x", "left_y", "right_x", "right_y", "disparity_x", "disparity_y")
#: the components ``check`` tests: the left view's, and the disparity that shows a shift along the ray
TESTED = ("left_x", "left_y", "disparity_x")
#: the components whose mean ``check`` also tests against a pose model: the left view's, whose mean the
#: poses move; the disparity's barely moves with them (both views see the kinematics' error alike)
POSED = ("left_x", "left_y")


def _project(X: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """``[..., 3]`` camera points -> ``[..., 2]`` pixels with OpenCV's model."""
    import cv2

    flat = X.reshape(-1, 3).astype(np.float64)
    d = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    uv, _ = cv2.projectPoints(flat, np.zeros(3), np.zeros(3), np.asarray(K, np.float64), d)
    return uv.reshape(*X.shape[:-1], 2)


def _match(uv: np.ndarray, obs: np.ndarray, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``([F], [F, 2])`` error and signed residual of observed tips ``obs [F, 2, 2]`` (``seen [F, 2]``)
    against predicted ``uv [F, 2, 2]``, matched order-free."""
    d = np.linalg.norm(obs[:, :, None] - uv[:, None], axis=-1)    # [F, observed, predicted]
    same = np.where(seen[:, 0], d[:, 0, 0], 0) + np.where(seen[:, 1], d[:, 1, 1], 0)
    swap = np.where(seen[:, 0], d[:, 0, 1], 0) + np.where(seen[:, 1], d[:, 1, 0], 0)
    both = seen.all(axis=1)
    k = np.where(seen[:, 0], 0, 1)                                 # the one observed tip
    nearest = d[np.arange(len(d)), k].argmin(axis=1)
    err = np.where(both, np.minimum(same, swap) / 2.0, d[np.arange(len(d)), k, nearest])
    one = obs[np.arange(len(d)), k] - uv[np.arange(len(d)), nearest]
    return err, np.where(both[:, None], obs.mean(axis=1) - uv.mean(axis=1), one)


def tip_residuals(T_cam_base: np.ndarray, cp: np.ndarray, jaw: np.ndarray | None, valid: np.ndarray,
                  tips_uv: np.ndarray, K: np.ndarray, dist: np.ndarray | None,
                  R: np.ndarray | None = None, t: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``([N], [N, 2])`` per-frame error (px) and signed residual (observed - predicted, px) of the
    predicted tips against the observed ones (module docstring).

    Args:
        T_cam_base: ``[4, 4]`` reported frame -> left camera (m).
        cp: ``[N, 4, 4]`` reported measured_cp (NaN where unpaired); jaw: ``[N]`` or None (closed).
        valid: ``[N]`` kinematics paired.
        tips_uv: ``[N, 2, 2]`` observed tips (working px, NaN missing), in the camera ``K``/``dist`` sees.
        R, t: ``X_view = R X_left + t`` into the camera that observed ``tips_uv`` (None: the left one).
    """
    pred = predict_tips(np.asarray(T_cam_base, np.float64), np.nan_to_num(cp), jaw)
    if R is not None:
        pred = pred @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    ok = np.asarray(valid, bool) & (pred[..., 2] > 1e-6).all(axis=1)
    seen = np.isfinite(tips_uv).all(axis=-1)
    err, res = np.full(len(cp), np.nan), np.full((len(cp), 2), np.nan)
    frames = np.flatnonzero(ok & seen.any(axis=1))
    if frames.size:
        err[frames], res[frames] = _match(_project(pred[frames], K, dist), tips_uv[frames], seen[frames])
    return err, res


def tip_reprojection_px(T_cam_base: np.ndarray, cp: np.ndarray, jaw: np.ndarray | None, valid: np.ndarray,
                        tips_uv: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """``[N]`` per-frame error (px) in the left view (:func:`tip_residuals`' first output)."""
    return tip_residuals(T_cam_base, cp, jaw, valid, tips_uv, K, dist)[0]


def arm_tips_uv(keypoints: np.ndarray, arm: str) -> np.ndarray:
    """``[N, 2, 2]`` the jaw tips of ``arm`` from ``[N, 14, 2]`` keypoints (index = id - 1)."""
    return np.asarray(keypoints)[:, np.asarray(TIP_IDS[arm]) - 1]


def recording_reprojection_px(recording, arm: str, T_cam_base: np.ndarray,
                              keypoints: np.ndarray | None = None) -> np.ndarray:
    """``[N]`` per-frame left-view error of ``arm`` of a loaded recording (``keypoints`` default: its labels)."""
    return recording_residuals(recording, arm, T_cam_base, keypoints, right=False).error


@dataclass
class Residuals:
    """Per-frame error and signed residual of one arm of a recording, per view.

    Attributes:
        error: ``[N]`` left-view error (px); ``residual``: ``[N, 2]`` left signed residual (px).
        error_right, residual_right: the same in the right view, or None without right keypoints.
        pose: ``[N, 3]`` the pose feature (:func:`~surgcalib.calib.pose_bias.tip_midpoints`), or None.
    """

    error: np.ndarray
    residual: np.ndarray
    error_right: np.ndarray | None = None
    residual_right: np.ndarray | None = None
    pose: np.ndarray | None = None

    @property
    def stereo(self) -> bool:
        """Whether the right view was measured on at least one frame."""
        return self.error_right is not None and bool(np.isfinite(self.error_right).any())

    def components(self) -> dict[str, np.ndarray]:
        """``[N]`` per-frame series of :data:`COMPONENTS` (the right and disparity ones only with stereo)."""
        out = {"left_x": self.residual[:, 0], "left_y": self.residual[:, 1]}
        if self.stereo:
            out.update(right_x=self.residual_right[:, 0], right_y=self.residual_right[:, 1],
                       disparity_x=self.residual[:, 0] - self.residual_right[:, 0],
                       disparity_y=self.residual[:, 1] - self.residual_right[:, 1])
        return out


def recording_residuals(recording, arm: str, T_cam_base: np.ndarray, keypoints: np.ndarray | None = None,
                        keypoints_right: np.ndarray | None = None, right: bool = True) -> Residuals:
    """:class:`Residuals` of ``arm`` of a loaded recording. ``keypoints`` default: its left labels; the right
    view uses ``keypoints_right``, else the right labels when the left are labels (``right``: measure it)."""
    kp = recording.kp_left if keypoints is None else keypoints
    cam = recording.camera
    args = (T_cam_base, recording.cp[arm], recording.jaw[arm], recording.valid[arm])
    out = Residuals(*tip_residuals(*args, arm_tips_uv(kp, arm), cam.K_left, cam.dist_left),
                    pose=tip_midpoints(*args[1:]))
    kp_r = right_keypoints(recording, keypoints, keypoints_right)
    if right and kp_r is not None:
        out.error_right, out.residual_right = tip_residuals(*args, arm_tips_uv(kp_r, arm), cam.K_right,
                                                            cam.dist_right, cam.R, cam.T)
    return out


def clipped(values: np.ndarray) -> np.ndarray:
    """``values`` ``[N]`` (NaN: no value) clipped to :data:`CLIP_MADS` robust standard deviations about
    their median (NaN kept)."""
    v = np.asarray(values, np.float64)
    f = np.isfinite(v)
    if not f.any():
        return v
    med = np.median(v[f])
    spread = CLIP_MADS * 1.4826 * np.median(np.abs(v[f] - med))
    return np.clip(v, med - spread, med + spread) if spread > 0 else v


def bias(values: np.ndarray, block: int = BLOCK_FRAMES) -> dict[str, Any]:
    """``{mean_px, se_px, sd_px, n_frames, n_blocks}`` of the per-frame series ``values`` ``[N]`` (NaN: no
    value): the mean of the :func:`clipped` values, their standard deviation, and the mean's standard
    error from the means of blocks of ``block`` consecutive frames
    (None with fewer than :data:`MIN_BLOCKS` blocks)."""
    v = clipped(values)
    f = np.flatnonzero(np.isfinite(v))
    if not f.size:
        return {"mean_px": None, "se_px": None, "sd_px": None, "n_frames": 0, "n_blocks": 0}
    ids = f // block
    means = np.array([v[f[ids == b]].mean() for b in np.unique(ids)])
    se = float(means.std(ddof=1) / np.sqrt(len(means))) if len(means) >= MIN_BLOCKS else None
    return {"mean_px": float(v[f].mean()), "se_px": se, "sd_px": float(v[f].std()), "n_frames": int(f.size),
            "n_blocks": len(means)}


def _quantiles(errors_px: np.ndarray) -> dict[str, Any]:
    e = errors_px[np.isfinite(errors_px)]
    out: dict[str, Any] = {"n_frames": int(e.size), "mean_px": float(e.mean()) if e.size else None}
    for q in BAND_QUANTILES:
        out[f"p{q}_px"] = float(np.percentile(e, q)) if e.size else None
    return out


def _only(a: np.ndarray | None, keep: np.ndarray | None) -> np.ndarray | None:
    if a is None or keep is None:
        return a
    out = np.full_like(a, np.nan)
    out[keep] = a[keep]
    return out


def band(errors_px: np.ndarray, size: tuple[int, int], frames: np.ndarray | None = None) -> dict[str, Any]:
    """The distribution of left-view per-frame errors: ``calibration.json`` ``arms.<ARM>.reprojection``
    without the right view and the bias (:func:`residual_band` has them).

    Keys: ``measure`` (what the numbers are), ``size`` ``[W, H]`` (the working size the pixels are at),
    ``n_frames`` (frames with an error), ``mean_px``, ``p50_px``, ``p75_px``, ``p90_px``, ``p95_px``
    (None without any frame).
    """
    e = np.asarray(errors_px, np.float64)
    if frames is not None:
        e = e[np.asarray(frames)]
    return {"measure": "per-frame mean jaw-tip reprojection error (px) of the kinematics under T_cam_base, "
                       "observed tips matched order-free", "size": [int(size[0]), int(size[1])], **_quantiles(e)}


def pose_models(res: Residuals, keep: np.ndarray | None = None) -> dict[str, Any] | None:
    """``{feature, <component>: {...model, residual}}`` for the :data:`POSED` components of ``res`` on the
    frames ``keep`` (default all): each one's :func:`~surgcalib.calib.pose_bias.fit_pose_model` and the
    :func:`bias` of its values minus the model's prediction. None without a pose or with too few blocks."""
    if res.pose is None:
        return None
    out: dict[str, Any] = {"feature": FEATURE}
    comps = res.components()
    for k in POSED:
        v = clipped(_only(comps[k], keep))
        model = fit_pose_model(res.pose, v, BLOCK_FRAMES)
        if model is not None:
            out[k] = {**model, "residual": bias(v - predicted_px(model, res.pose))}
    return out if len(out) > 1 else None


def residual_band(res: Residuals, size: tuple[int, int], frames: np.ndarray | None = None) -> dict[str, Any]:
    """:func:`band` of ``res`` on ``frames`` (default all), with ``right`` (the right view's quantiles, with
    stereo) and ``bias`` (``block_frames``, per component of :meth:`Residuals.components` its :func:`bias`
    and, with enough frames, ``pose``: the :func:`pose_models`)."""
    keep = None
    if frames is not None:
        keep = np.zeros(len(res.error), bool)
        keep[np.asarray(frames)] = True
    out = band(_only(res.error, keep), size)
    if res.stereo:
        out["right"] = _quantiles(_only(res.error_right, keep))
    out["bias"] = {"block_frames": BLOCK_FRAMES,
                   **{k: bias(_only(v, keep)) for k, v in res.components().items()}}
    models = pose_models(res, keep)
    if models is not None:
        out["bias"]["pose"] = models
    return out


def calibration_band(recording, arm: str, T_cam_base: np.ndarray, frames: np.ndarray,
                     keypoints: np.ndarray | None = None, keypoints_right: np.ndarray | None = None) -> dict[str, Any]:
    """:func:`residual_band` of ``arm`` on the calibration's own ``frames`` (the frames it tried), with the
    keypoints it used (``None``: the recording's labels, both views) and the lag the recording was loaded with."""
    res = recording_residuals(recording, arm, T_cam_base, keypoints, keypoints_right)
    out = residual_band(res, recording.size, frames)
    out["lag"] = int(recording.lag[arm])
    return out


def bias_shift(recorded: dict[str, Any], now: dict[str, Any]) -> dict[str, Any] | None:
    """How far a component's mean ``now`` (:func:`bias` of a new recording) lies from the ``recorded`` one
    (the calibration's band): ``{mean_px, band_mean_px, shift_px, se_px, z, sd_px, shift_sd}`` with the two
    standard errors combined, and the shift in the band's per-frame standard deviations (``shift_sd``;
    None when the band has none); None when either lacks a mean or a standard error."""
    if any(not isinstance(d.get(k), (int, float)) for d in (recorded, now) for k in ("mean_px", "se_px")):
        return None
    se = max(float(np.hypot(recorded["se_px"], now["se_px"])), 1e-9)
    shift = float(now["mean_px"] - recorded["mean_px"])
    sd = recorded.get("sd_px")
    return {"mean_px": float(now["mean_px"]), "band_mean_px": float(recorded["mean_px"]), "shift_px": shift,
            "se_px": se, "z": shift / se, "sd_px": sd,
            "shift_sd": shift / sd if isinstance(sd, (int, float)) and sd > 0 else None}


def pose_bias_shift(recorded: dict[str, Any], pose: np.ndarray, values: np.ndarray,
                    block: int) -> dict[str, Any] | None:
    """:func:`bias_shift` of a new recording's ``values [N]`` minus what the band's pose model ``recorded``
    (one component of :func:`pose_models`) predicts at its ``pose [N, 3]``, against the calibration's own
    such residual; the standard error also holds the prediction's (at the new recording's mean pose,
    ``prediction_se_px``). ``predicted_shift_px``: how far the model moves the mean from the
    calibration's poses to these."""
    v = np.asarray(values, np.float64)
    use = np.isfinite(v) & np.isfinite(pose).all(axis=1)
    if not use.any():
        return None
    predicted = predicted_px(recorded, pose)
    shift = bias_shift(recorded["residual"], bias(np.where(use, v - predicted, np.nan), block))
    if shift is None:
        return None
    prediction_se = prediction_se_px(recorded, pose[use])
    se = float(np.hypot(shift["se_px"], prediction_se))
    # the move of the mean that the model predicts from the calibration's poses to these (its mean over
    # the calibration's own frames is the intercept: the features are centred there)
    moved = float(predicted[use].mean() - recorded["coef_px"][0])
    return {**shift, "se_px": se, "z": shift["shift_px"] / se, "predicted_shift_px": moved,
            "prediction_se_px": prediction_se}
