"""Tool-tip errors of one arm in one recording under one ``T_cam_base`` (the paper's protocol).

Per frame (``docs/conventions.md`` for frames and units):

1. predicted tips ``X̂ = T_cam_base · cp_n · tip_local(jaw_n)`` in the left camera, where
   ``tip_local(j) = (0, ±L sin(j/2), L cos(j/2))`` (L = 10.2 mm, jaw clamped at 0) is the LND's jaw-tip
   position in the measured_cp frame (:mod:`surgcalib.kinematics.tips`); no refitting of any kind;
2. 2D: project ``X̂`` with the left camera (distortion as in the recording), match the two labelled
   tips order-free (the assignment with the smaller summed distance), error per tip in px; in mm as
   ``px · Z / f_x`` with ``Z`` the depth of the triangulated labelled tip;
3. 3D: triangulate the labelled tips (left/right correspondence chosen by the epipolar error and the
   tips' plausible separation, since either camera's tip labels may be swapped; gold-standard
   triangulation), match order-free, error per
   tip in mm, split into the part along the camera ray through the labelled tip and the lateral rest;
4. with ground truth (twin), the 3D error against the true tips too.

Frames without kinematics (lag), without both tip labels, or with a tip behind the camera are skipped
and counted in :class:`TipErrors` ``skipped``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from surgcalib.data.recording import TIP_IDS, Recording
from surgcalib.data.stereo import StereoCamera, epipolar_error_px
from surgcalib.geometry.triangulate import triangulate_points
from surgcalib.kinematics import JAW_LENGTH
from surgcalib.kinematics.tips import predict_tips

#: the two assignments of two predictions to two labels
_SWAP = np.array([1, 0])


def project(X: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """``[..., 3]`` camera points → ``[..., 2]`` pixels with OpenCV's model (``cv2.projectPoints``)."""
    flat = X.reshape(-1, 3)
    uv, _ = cv2.projectPoints(flat, np.zeros(3), np.zeros(3), K, dist)
    return uv.reshape(*X.shape[:-1], 2)


def match_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order-free matching of two points to two points.

    Args:
        a, b: ``[F, 2, D]``.

    Returns:
        ``(dist [F, 2], b_matched [F, 2, D])``: per point of ``a`` the distance to its partner in ``b``,
        under the assignment (identity or swap) with the smaller sum.
    """
    d_same = np.linalg.norm(a - b, axis=-1)
    b_swap = b[:, _SWAP]
    d_swap = np.linalg.norm(a - b_swap, axis=-1)
    swap = d_swap.sum(-1) < d_same.sum(-1)
    return np.where(swap[:, None], d_swap, d_same), np.where(swap[:, None, None], b_swap, b)


def _triangulate(camera: StereoCamera, uv_left: np.ndarray, uv_right: np.ndarray) -> np.ndarray:
    """``[F, 2, 3]`` gold-standard triangulation of ``[F, 2, 2]`` distorted pixel pairs."""
    F = len(uv_left)
    ul = cv2.undistortPoints(uv_left.reshape(-1, 1, 2), camera.K_left, camera.dist_left, P=camera.K_left)
    ur = cv2.undistortPoints(uv_right.reshape(-1, 1, 2), camera.K_right, camera.dist_right, P=camera.K_right)
    X = triangulate_points(camera.P_left, camera.P_right, ul.reshape(-1, 2), ur.reshape(-1, 2), refine=True)
    return np.asarray(X).reshape(F, 2, 3)


def _pairing_cost(camera: StereoCamera, uv_left: np.ndarray, uv_right: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``[F]`` epipolar error (px, both tips) + 10 px per mm the tips are further apart than two jaws can be,
    + a large penalty for a tip behind the camera."""
    F = len(uv_left)
    epi = epipolar_error_px(camera, uv_left.reshape(-1, 2), uv_right.reshape(-1, 2)).reshape(F, 2).sum(-1)
    excess_mm = np.clip(np.linalg.norm(X[:, 0] - X[:, 1], axis=-1) - 2 * JAW_LENGTH, 0.0, None) * 1000.0
    behind = ~(X[..., 2] > 0).all(-1)
    return epi + 10.0 * excess_mm + 1e6 * behind


def triangulate_tips(camera: StereoCamera, uv_left: np.ndarray, uv_right: np.ndarray) -> np.ndarray:
    """``[F, 2, 3]`` labelled tips in the left camera from ``[F, 2, 2]`` left/right labels (working size).

    Either camera's tip labels may be swapped, so both pairings are triangulated and the one with the
    smaller :func:`_pairing_cost` is kept: the epipolar error alone cannot tell them apart when the tips
    lie along an epipolar line (horizontal baseline, tips side by side), but the wrong pairing then puts
    the tips centimetres apart in depth. Gold-standard triangulation (DLT + LM on undistorted pixels,
    ``P_l = K_L[I|0]``, ``P_r = K_R[R|T]``).
    """
    if len(uv_left) == 0:
        return np.zeros((0, 2, 3))
    swapped = uv_right[:, _SWAP]
    X_same = _triangulate(camera, uv_left, uv_right)
    X_swap = _triangulate(camera, uv_left, swapped)
    use_swap = _pairing_cost(camera, uv_left, swapped, X_swap) < _pairing_cost(camera, uv_left, uv_right, X_same)
    return np.where(use_swap[:, None, None], X_swap, X_same)


@dataclass
class TipErrors:
    """Per-frame tip errors of one arm in one recording (tips matched order-free; NaN = not measurable).

    Attributes:
        arm, video: which.
        frames: ``[F]`` image frame indices evaluated (kinematics paired, both tips labelled left).
        px: ``[F, 2]`` 2D error per tip at the working size (px).
        mm2d: ``[F, 2]`` 2D error in mm (``px · Z / f_x``); NaN without a triangulated depth.
        mm3d: ``[F, 2]`` 3D error vs the triangulated labels (mm); lateral / along: its split (mm, ≥ 0).
        mm3d_true: ``[F, 2]`` 3D error vs the true tips (twin only, else NaN).
        px_true: ``[F, 2]`` 2D error vs the projected true tips (twin only, else NaN).
        pred_uv, label_uv: ``[F, 2, 2]`` projected predicted tips and the matched labels (px).
        pred_cam: ``[F, 2, 3]`` predicted tips in the camera (m).
        skipped: reason -> number of frames not evaluated.
        notes: sentences for the report (e.g. jaw assumed closed).
    """

    arm: str
    video: int
    frames: np.ndarray
    px: np.ndarray
    mm2d: np.ndarray
    mm3d: np.ndarray
    lateral: np.ndarray
    along: np.ndarray
    mm3d_true: np.ndarray
    px_true: np.ndarray
    pred_uv: np.ndarray
    label_uv: np.ndarray
    pred_cam: np.ndarray
    skipped: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def tip_errors(recording: Recording, arm: str, T_cam_base: np.ndarray,
               true_tips: np.ndarray | None = None) -> TipErrors:
    """Evaluate ``T_cam_base`` on ``arm`` of ``recording`` (see the module docstring).

    Args:
        recording: loaded with ``undistort=False`` (labels and projection both distorted).
        arm: ``"PSM1"`` or ``"PSM3"``.
        T_cam_base: ``[4, 4]`` reported frame → left camera (m).
        true_tips: ``[N, 2, 3]`` true tips in the left camera per image frame (m), NaN unknown; or None.
    """
    cam = recording.camera
    ids = np.asarray(TIP_IDS[arm]) - 1
    lab_l = recording.kp_left[:, ids]
    lab_r = recording.kp_right[:, ids]
    valid = recording.valid[arm]
    has_l = np.isfinite(lab_l).all(axis=(1, 2))
    notes = []
    jaw = recording.jaw[arm]
    if jaw is None:
        notes.append(f"video {recording.video} {arm}: no gripper_angle.yaml: jaws assumed closed for the tips")
    pred_all = predict_tips(np.asarray(T_cam_base, np.float64), np.nan_to_num(recording.cp[arm]), jaw)
    in_front = (pred_all[..., 2] > 1e-6).all(axis=1)
    use = valid & has_l & in_front
    skipped = {"no kinematics (lag/length)": int((~valid).sum()),
               "tips not both labelled (left)": int((valid & ~has_l).sum()),
               "predicted tip behind the camera": int((valid & has_l & ~in_front).sum())}
    frames = np.flatnonzero(use)
    pred = pred_all[frames]
    F = len(frames)
    pred_uv = project(pred, cam.K_left, cam.dist_left) if F else np.zeros((0, 2, 2))
    px, label_uv = match_pairs(pred_uv, lab_l[frames])

    # 3D labels where both cameras labelled both tips
    has_r = np.isfinite(lab_r[frames]).all(axis=(1, 2))
    X_lab = np.full((F, 2, 3), np.nan)
    if has_r.any():
        X_lab[has_r] = triangulate_tips(cam, lab_l[frames][has_r], lab_r[frames][has_r])
    # depth of the labelled tip each 2D error was matched to
    swap2d = ~np.all(label_uv == lab_l[frames], axis=(1, 2))
    X_for_2d = np.where(swap2d[:, None, None], X_lab[:, _SWAP], X_lab)
    mm2d = px * X_for_2d[..., 2] / cam.K_left[0, 0] * 1000.0

    mm3d, lateral, along = _errors_3d(pred, X_lab)
    mm3d_true, px_true = _true_errors(pred, pred_uv, true_tips, frames, cam)
    return TipErrors(arm=arm, video=recording.video, frames=frames, px=px, mm2d=mm2d, mm3d=mm3d,
                     lateral=lateral, along=along, mm3d_true=mm3d_true, px_true=px_true, pred_uv=pred_uv,
                     label_uv=label_uv, pred_cam=pred, skipped=skipped, notes=notes)


def _errors_3d(pred: np.ndarray, X_lab: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(mm3d, lateral, along) [F, 2]`` mm: each predicted tip against the nearer triangulated label,
    split across and along the camera ray."""
    d3, X_match = match_pairs(pred, X_lab)
    e = pred - X_match
    ray = X_match / np.linalg.norm(X_match, axis=-1, keepdims=True)
    along_signed = np.sum(e * ray, axis=-1)
    along = np.abs(along_signed) * 1000.0
    lateral = np.linalg.norm(e - along_signed[..., None] * ray, axis=-1) * 1000.0
    mm3d = d3 * 1000.0

    return mm3d, lateral, along


def _true_errors(pred: np.ndarray, pred_uv: np.ndarray, true_tips: np.ndarray | None, frames: np.ndarray,
                 cam: StereoCamera) -> tuple[np.ndarray, np.ndarray]:
    """``(mm3d_true, px_true) [F, 2]``: the predicted tips against the true ones where known (NaN elsewhere)."""
    F = len(frames)
    mm3d_true = np.full((F, 2), np.nan)
    px_true = np.full((F, 2), np.nan)
    if true_tips is not None:
        Xt = np.asarray(true_tips, np.float64)[frames]
        ok = np.isfinite(Xt).all(axis=(1, 2))
        if ok.any():
            d, _ = match_pairs(pred[ok], Xt[ok])
            mm3d_true[ok] = d * 1000.0
            d_uv, _ = match_pairs(pred_uv[ok], project(Xt[ok], cam.K_left, cam.dist_left))
            px_true[ok] = d_uv
    return mm3d_true, px_true


def summarize(errors: list[TipErrors]) -> dict[str, float | int]:
    """Mean/median over every tip of ``errors`` (one recording or several): the metrics.json entry.

    Keys: ``tip_2d_px_mean/median``, ``tip_2d_mm_mean/median``, ``tip_3d_mm_mean/median``,
    ``tip_3d_lateral_mm_mean``, ``tip_3d_along_ray_mm_mean``, ``tip_3d_true_mm_mean/median`` and
    ``tip_2d_true_px_mean`` (twin), ``n_frames``, ``n_frames_3d``, ``n_frames_skipped``.
    """
    def cat(name: str) -> np.ndarray:
        arrs = [getattr(e, name).reshape(-1) for e in errors]
        a = np.concatenate(arrs) if arrs else np.zeros(0)
        return a[np.isfinite(a)]

    def stat(a: np.ndarray, fn) -> float | None:
        return float(fn(a)) if a.size else None

    out: dict[str, float | int | None] = {}
    for key, name in (("tip_2d_px", "px"), ("tip_2d_mm", "mm2d"), ("tip_3d_mm", "mm3d"),
                      ("tip_3d_true_mm", "mm3d_true")):
        a = cat(name)
        out[f"{key}_mean"] = stat(a, np.mean)
        out[f"{key}_median"] = stat(a, np.median)
    out["tip_3d_lateral_mm_mean"] = stat(cat("lateral"), np.mean)
    out["tip_3d_along_ray_mm_mean"] = stat(cat("along"), np.mean)
    out["tip_2d_true_px_mean"] = stat(cat("px_true"), np.mean)
    out["n_frames"] = int(sum(len(e.frames) for e in errors))
    out["n_frames_3d"] = int(sum(int(np.isfinite(e.mm3d).all(axis=1).sum()) for e in errors))
    out["n_frames_skipped"] = int(sum(sum(e.skipped.values()) for e in errors))
    return out
