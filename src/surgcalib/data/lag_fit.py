"""The rigid fit behind :mod:`surgcalib.data.lag`: one ``T_cam_ref`` per candidate lag, convention-free.

For the paired frames of one candidate lag, one rigid ``T_cam_ref`` maps the arm's keypoints in the
reported frame (``P [F, 7, 3]``, forward kinematics of the paired samples) onto its left-image labels.
Only what does not depend on a labelling convention enters: the jaw-pivot dot, and the tips, shaft dots
and wrist dots as unordered pairs whose assignment (as labelled or swapped) is resolved per frame under
the current pose, as tips get swapped and a labeller may call either dot of a pair by the first id
(e.g. the one facing the camera). Initial pose: Kabsch-Umeyama on the stereo-triangulated pair
midpoints and pivot (exact whichever dot is which), else SQPnP pairing each left label with its pair's
midpoint; then Levenberg-Marquardt (scipy) on the left reprojection error, once more on the best-fitting
:data:`KEEP_FRACTION` of the points (the same share at every lag, so that trimming cannot favour one).
Stereo depth noise (several mm) does not enter the score.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from surgcalib.data.recording import ARM_KEYPOINT_IDS, Recording
from surgcalib.errors import SurgcalibError
from surgcalib.geometry.registration import kabsch_umeyama
from surgcalib.geometry.triangulate import triangulate_points

#: fewest stereo midpoints for the Kabsch initialisation (else SQPnP on the left labels)
MIN_STEREO_POINTS = 12
#: share of a fit's labelled points that it is scored on (the best-fitting ones)
KEEP_FRACTION = 0.85
#: the arm's unordered keypoint pairs (0-based local indices): tips (4, 5), shaft dots (1, 7), wrist dots (2, 6)
_PAIRS = ((3, 4), (0, 6), (1, 5))
#: the jaw-pivot dot's local index
_PIVOT = 2
#: convention-free points for the initial pose: the pivot, and the midpoint of each pair (index pairs)
_MIDPOINTS = ((_PIVOT, _PIVOT),) + _PAIRS


@dataclass
class Observations:
    """One arm's left labels ``uv [N, 7, 2]`` (local index order, NaN = none), the triangulated
    :data:`_MIDPOINTS` ``X [N, 4, 3]`` (NaN: not labelled in both images) and ``seen [N]`` (any label)."""

    uv: np.ndarray
    X: np.ndarray
    seen: np.ndarray

    def select(self, frames: np.ndarray) -> Observations:
        """The observations of image frames ``frames``."""
        return Observations(self.uv[frames], self.X[frames], self.seen[frames])


def midpoints(a: np.ndarray) -> np.ndarray:
    """``[..., 7, D]`` → ``[..., 4, D]`` the :data:`_MIDPOINTS` (NaN where one end is missing)."""
    return np.stack([0.5 * (a[..., i, :] + a[..., j, :]) for i, j in _MIDPOINTS], axis=-2)


def observations(recording: Recording, arm: str) -> Observations:
    """The labels of ``arm`` that the fit uses, and its triangulated midpoints (:class:`Observations`)."""
    cam = recording.camera
    ids = np.asarray(ARM_KEYPOINT_IDS[arm]) - 1
    left, right = midpoints(recording.kp_left[:, ids]), midpoints(recording.kp_right[:, ids])
    ok = np.isfinite(left).all(-1) & np.isfinite(right).all(-1)
    X = np.full(left.shape[:2] + (3,), np.nan)
    if ok.any():
        ul = cv2.undistortPoints(left[ok].reshape(-1, 1, 2), cam.K_left, cam.dist_left, P=cam.K_left)
        ur = cv2.undistortPoints(right[ok].reshape(-1, 1, 2), cam.K_right, cam.dist_right, P=cam.K_right)
        X[ok] = np.asarray(triangulate_points(cam.P_left, cam.P_right, ul.reshape(-1, 2), ur.reshape(-1, 2)))
    X[~(X[..., 2] > 0)] = np.nan
    uv = recording.kp_left[:, ids].astype(np.float64)
    return Observations(uv=uv, X=X, seen=np.isfinite(uv).all(-1).any(-1))


@dataclass
class RigidFit:
    """A candidate's fit: trimmed 6-dof-corrected RMS (px), points scored, median 3D residual (mm), and
    the reprojection residual ``resid_px [n, 2]`` of every labelled point (all of them, in frame order)
    with the index ``frame [n]`` (into the fitted frames) of its frame, which the lag's comparisons use."""

    rms: float
    n_points: int
    residual_mm: float
    resid_px: np.ndarray
    frame: np.ndarray


def _project(P: np.ndarray, uv: np.ndarray, active: np.ndarray, x: np.ndarray, cam):
    """Residuals ``[n, 2]`` and Jacobians ``[n, 2, 6]`` of the active labels under pose ``x`` (rvec, tvec),
    each pair's assignment (as labelled or swapped) chosen per frame to fit best."""
    F = len(P)
    proj, J = cv2.projectPoints(P.reshape(-1, 3), x[:3], x[3:], cam.K_left, cam.dist_left)
    proj, J = proj.reshape(F, 7, 2), J[:, :6].reshape(F, 7, 2, 6)
    lab = np.where(active[..., None], uv, 0.0)
    perm = np.tile(np.arange(7), (F, 1))
    for i, j in _PAIRS:
        d = proj[:, [i, j], None] - lab[:, None, [i, j]]  # [F, model, label, 2]
        e = (d ** 2).sum(-1) * active[:, None, [i, j]]
        swap = e[:, 1, 0] + e[:, 0, 1] < e[:, 0, 0] + e[:, 1, 1]
        perm[swap, i], perm[swap, j] = j, i
    f, k = np.nonzero(active)
    m = perm[f, k]
    return proj[f, m] - uv[f, k], J[f, m]


def _refine(P: np.ndarray, uv: np.ndarray, active: np.ndarray, x: np.ndarray, cam) -> np.ndarray:
    """Levenberg-Marquardt (``scipy.optimize.least_squares``) on the reprojection error of the active
    labels from pose ``x``, each pair's assignment re-chosen at every evaluation."""
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def project(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = p.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = _project(P, uv, active, p, cam)
        return cache[key]

    sol = least_squares(lambda p: project(p)[0].reshape(-1), x, jac=lambda p: project(p)[1].reshape(-1, 6),
                        method="lm", xtol=1e-10, ftol=1e-10, max_nfev=80)
    return sol.x


def _initial_pose(P: np.ndarray, obs: Observations, cam) -> np.ndarray | None:
    """Pose ``(rvec, tvec)`` from convention-free correspondences: Kabsch on the triangulated
    :data:`_MIDPOINTS` when there are enough, else SQPnP pairing every left label with its pair's
    midpoint (a few mm off for a single dot or tip, which the refinement then resolves)."""
    stereo = np.isfinite(obs.X).all(-1)
    if stereo.sum() >= MIN_STEREO_POINTS:
        try:
            T = np.asarray(kabsch_umeyama(midpoints(P)[stereo], obs.X[stereo]).T)
            return np.concatenate([cv2.Rodrigues(T[:3, :3])[0].reshape(3), T[:3, 3]])
        except SurgcalibError:  # the midpoints do not spread (e.g. no motion): the pixels may still do
            pass
    mid = P.copy()
    for i, j in _PAIRS:
        mid[:, i] = mid[:, j] = 0.5 * (P[:, i] + P[:, j])
    ok2d = np.isfinite(obs.uv).all(-1)
    if ok2d.sum() < 6:
        return None
    ok, rvec, tvec = cv2.solvePnP(mid[ok2d], obs.uv[ok2d], cam.K_left, cam.dist_left, flags=cv2.SOLVEPNP_SQPNP)
    return np.concatenate([rvec.reshape(3), tvec.reshape(3)]) if ok else None


def fit_rigid(P: np.ndarray, obs: Observations, cam) -> RigidFit | None:
    """Rigid ``T_cam_ref`` from the reported keypoints ``P [F, 7, 3]`` of the paired samples to the left
    labels ``obs`` of their frames (module docstring); None when it fails."""
    Pm = midpoints(P)
    try:
        x = _initial_pose(P, obs, cam)
        if x is None:
            return None
        labelled = np.isfinite(obs.uv).all(-1)
        active = labelled
        for _ in range(2):
            x = _refine(P, obs.uv, active, x, cam)
            r, _ = _project(P, obs.uv, labelled, x, cam)
            err = np.linalg.norm(r, axis=1)
            keep = err <= np.quantile(err, KEEP_FRACTION)
            active = labelled.copy()
            active[np.nonzero(labelled)] = keep
    except (SurgcalibError, cv2.error, np.linalg.LinAlgError, ValueError):
        return None
    n = int(keep.sum())
    if n < 4:
        return None
    rms = math.sqrt(float((err[keep] ** 2).sum()) / (2 * n - 6))
    stereo = np.isfinite(obs.X).all(-1)
    pred = Pm[stereo] @ cv2.Rodrigues(x[:3])[0].T + x[3:]
    mm = float(np.median(np.linalg.norm(pred - obs.X[stereo], axis=1))) * 1e3 if stereo.any() else float("nan")
    return RigidFit(rms=rms, n_points=n, residual_mm=mm, resid_px=r, frame=np.nonzero(labelled)[0])
