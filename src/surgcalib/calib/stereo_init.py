"""The right view's keypoints in the kinematic initialisation (``stereo.init``): one depth scale.

From the left image alone the initialisation sees depth only through the apparent size of the labels,
so a model whose dimensions differ from the instrument's (a shorter jaw, dots elsewhere along the shaft)
puts every frame too near or too far by one common factor. A stereo pair sees depth through the
disparity, which needs no model dimension. :func:`depth_scale` compares, over the frames labelled in both
views, where the poses put two points that no labelling convention changes (the jaw pivot and the jaw
tips' midpoint) along the viewing ray with where the same labels triangulate; the median ratio ``s`` is
that common depth error, and :func:`scale_depth` moves every pose along its viewing ray by it (its
translation times ``s``, which leaves the left projections where they were to within the model's size).

Fitting the right labels' reprojection instead does not remove the bias: under a model of the wrong
size, a depth change that restores the apparent size lowers the reprojection cost in both views more
than the few pixels of disparity it costs.

When the jaw is hidden on most frames (a short clip that keeps it turned away), those two points are too
few, and the dots take their place: of each pair (shaft, wrist), whichever dot is labelled in both views,
against the pair's dot that faces the camera under the pose. Which dot carries which id is a labelling
convention, but only the camera-facing dot of a pair is visible, so this comparison needs no id; it is
off by at most the pair's radius times the change in the dot's angle to the camera that a wrong roll
makes (millimetres, against the centimetres a model of the wrong size puts the left view off).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from surgcalib.calib.pairs import PAIRS
from surgcalib.calib.pnp import MAD_SIGMA, PnPInit, shaft_keypoints
from surgcalib.data.stereo import StereoCamera, epipolar_error_px
from surgcalib.errors import ShapeError
from surgcalib.geometry.triangulate import triangulate_points

MIN_POINTS = 10
"""Points labelled in both views a depth scale needs; with fewer, none is applied."""
_PIVOT, _TIPS = 2, (3, 4)  # 0-based model indices
_DOT_PAIRS = PAIRS[1:]  # the shaft dots, the wrist dots
N_EXACT = 2
"""The first columns of :meth:`RightLabels.triangulated` and :func:`compared_points` are exact (the jaw
pivot, the tips' midpoint); the rest are the dot pairs', used only where those are too few."""


@dataclass(frozen=True)
class RightLabels:
    """One arm's keypoints in the right image and the stereo camera, at the working size (undistorted).

    Attributes:
        kp: ``[N, 7, 2]`` the arm's keypoints 1..7 in the right image (px, NaN = missing), indexed like
            the left keypoints they go with.
        camera: the :class:`~surgcalib.data.stereo.StereoCamera` at the working size.
    """

    kp: np.ndarray
    camera: StereoCamera

    def __post_init__(self) -> None:
        kp = np.asarray(self.kp)
        if kp.ndim != 3 or kp.shape[1:] != (7, 2):
            raise ShapeError(f"right keypoints: expected [N, 7, 2], got {list(kp.shape)}")

    def triangulated(self, kp_left: np.ndarray) -> np.ndarray:
        """``[N, 4, 3]`` triangulated in the left camera from both views' labels (m; NaN where not labelled
        in both): the jaw pivot, the tips' midpoint, then per dot pair (shaft, wrist) one dot
        (:func:`triangulated_dot`)."""
        from surgcalib.calib.stereo import triangulated_keypoints

        kp_l, kp_r = np.asarray(kp_left, np.float64), np.asarray(self.kp, np.float64)
        tri = triangulated_keypoints(self.camera, kp_l, kp_r)
        dots = [triangulated_dot(self.camera, kp_l[:, list(p)], kp_r[:, list(p)]) for p in _DOT_PAIRS]
        return np.stack([tri[:, _PIVOT], tri[:, list(_TIPS)].mean(1), *dots], axis=1)


def triangulated_dot(camera: StereoCamera, uv_left: np.ndarray, uv_right: np.ndarray) -> np.ndarray:
    """``[N, 3]`` one dot of a pair triangulated from ``[N, 2, 2]`` left and right labels of the pair (NaN
    where either view labels neither), whatever ids they carry.

    With one label of the pair in a view, that label is the dot the view sees; the left and right labels
    matched are those with the smaller epipolar error. With both labelled in both views, the pairing of
    the two (as labelled or exchanged) with the smaller summed epipolar error is triangulated and the
    dot nearer the camera kept: the one that faces it.
    """
    uv_left, uv_right = np.asarray(uv_left, np.float64), np.asarray(uv_right, np.float64)
    N = len(uv_left)
    out = np.full((N, 3), np.nan)
    hl, hr = np.isfinite(uv_left).all(-1), np.isfinite(uv_right).all(-1)  # [N, 2]
    a, b = np.meshgrid(np.arange(2), np.arange(2), indexing="ij")
    a, b = a.ravel(), b.ravel()  # the four (left label, right label) combinations
    have = hl[:, a] & hr[:, b]  # [N, 4]
    n, c = np.nonzero(have)
    if not len(n):
        return out
    X = np.full((N, 4, 3), np.nan)
    epi = np.full((N, 4), np.inf)
    ul, ur = uv_left[n, a[c]], uv_right[n, b[c]]
    X[n, c] = np.asarray(triangulate_points(camera.P_left, camera.P_right, ul, ur, refine=True))
    epi[n, c] = epipolar_error_px(camera, ul, ur)
    best = np.argmin(epi, axis=1)
    pick = X[np.arange(N), best]
    both = hl.all(1) & hr.all(1)
    if both.any():
        same = epi[both][:, [0, 3]]  # (0, 0), (1, 1)
        cross = epi[both][:, [1, 2]]  # (0, 1), (1, 0)
        pairs = np.where((cross.sum(1) < same.sum(1))[:, None], [1, 2], [0, 3])
        cand = np.take_along_axis(X[both], pairs[..., None], axis=1)  # [m, 2, 3]
        near = np.argmin(np.linalg.norm(cand, axis=-1), axis=1)
        pick[both] = cand[np.arange(len(cand)), near]
    rows = np.isfinite(epi).any(1)
    out[rows] = pick[rows]
    return out


@dataclass(frozen=True)
class DepthScale:
    """Result of :func:`depth_scale`.

    Attributes:
        scale: the factor on every pose's distance (1.0: not applied).
        n_points: points that measured it.
        se: its standard error (robust: 1.4826 · MAD / sqrt(n); NaN when not measured).
        applied: ``scale`` was measured by at least :data:`MIN_POINTS` points.
        compared: the poses were compared with triangulated labels at all (False: no right view to do so).
        dots: the dots were among the points (the jaw's were too few).
    """

    scale: float = 1.0
    n_points: int = 0
    se: float = float("nan")
    applied: bool = False
    compared: bool = False
    dots: bool = False

    @property
    def reason(self) -> str:
        """What was done, in words (for ``calibration.json`` and the summary page)."""
        which = ("the jaw pivot, the tips' midpoint, the shaft and wrist dots (the jaw's points alone were "
                 f"fewer than {MIN_POINTS})" if self.dots else "the jaw pivot, the tips' midpoint")
        if self.applied:
            return (f"scale {self.scale:.4f} ± {self.se:.4f} from {self.n_points} points ({which}) labelled in both "
                    "views: the initial poses moved along their viewing rays to where the labels triangulate")
        if self.compared:
            return (f"not applied: {self.n_points} points ({which}) labelled in both views on initialised frames, "
                    f"need {MIN_POINTS}: the initial depth is the left view's alone")
        return "not measured (no right keypoints, or stereo.init off)"

    def to_dict(self) -> dict:
        return {"scale": self.scale, "points": self.n_points, "se": self.se, "applied": self.applied,
                "dots": self.dots, "reason": self.reason}


def compared_points(psm, init: PnPInit) -> np.ndarray:
    """``[N, 4, 3]`` what :meth:`RightLabels.triangulated` is compared with, under each pose of ``init`` in
    the left camera (NaN where the frame is not ok): the jaw pivot, the tips' midpoint, then of each dot
    pair (shaft, wrist) the dot nearer the camera."""
    out = np.full((len(init.ok), N_EXACT + len(_DOT_PAIRS), 3), np.nan)
    ok = init.ok
    if ok.any():
        model = shaft_keypoints(psm, init.alpha[ok], init.theta_l[ok], init.theta_r[ok])  # [n, 7, 3]
        T = init.T_cam_shaft[ok]
        cam = np.einsum("nij,nkj->nki", T[:, :3, :3], model) + T[:, None, :3, 3]
        dots = [cam[:, list(p)] for p in _DOT_PAIRS]  # [n, 2, 3] each
        near = [d[np.arange(len(d)), np.argmin(np.linalg.norm(d, axis=-1), axis=1)] for d in dots]
        out[ok] = np.stack([cam[:, _PIVOT], cam[:, list(_TIPS)].mean(1), *near], axis=1)
    return out


def depth_scale(posed: np.ndarray, triangulated: np.ndarray, n_exact: int | None = None) -> DepthScale:
    """The common factor between where the poses put points along their rays and where they triangulate.

    Args:
        posed: ``[N, P, 3]`` points under the poses (left camera, m; NaN: none).
        triangulated: ``[N, P, 3]`` the same points triangulated from both views (NaN: not labelled in both).
        n_exact: the first ``n_exact`` of the ``P`` points are exact and the rest approximate: the rest
            are used only when the exact ones number fewer than :data:`MIN_POINTS` (None: all exact).
    """
    posed, tri = np.asarray(posed, np.float64), np.asarray(triangulated, np.float64)
    if posed.shape != tri.shape:
        raise ShapeError(f"depth scale: posed {list(posed.shape)} and triangulated {list(tri.shape)} differ")
    d = np.linalg.norm(posed, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = (tri * posed).sum(-1) / d ** 2  # the triangulated point's distance along the posed ray, over |posed|
    valid = np.isfinite(ratio) & (ratio > 0)
    dots = n_exact is not None and int(valid[:, :n_exact].sum()) < MIN_POINTS
    if n_exact is not None and not dots:
        valid[:, n_exact:] = False
    ratio = ratio[valid]
    if len(ratio) < MIN_POINTS:
        return DepthScale(n_points=len(ratio), compared=True, dots=dots)
    s = float(np.median(ratio))
    se = float(MAD_SIGMA * np.median(np.abs(ratio - s)) / np.sqrt(len(ratio)))
    return DepthScale(s, len(ratio), se, True, compared=True, dots=dots)


def scale_depth(init: PnPInit, scale: float) -> PnPInit:
    """``init`` with every pose's translation times ``scale`` (each pose moved along its viewing ray)."""
    T = init.T_cam_shaft.copy()
    T[:, :3, 3] *= scale
    return replace(init, T_cam_shaft=T)


def shift_reference(T_cam_ref: np.ndarray, centre_cam: np.ndarray, scale: float) -> np.ndarray:
    """``T_cam_ref`` whose mapped workspace lies ``scale`` times as far from the camera: its translation
    plus ``(scale - 1)`` times the workspace centre ``centre_cam`` (left camera, m)."""
    T = np.array(T_cam_ref, dtype=np.float64)
    T[:3, 3] += (scale - 1.0) * np.asarray(centre_cam, np.float64)
    return T
