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
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from surgcalib.calib.pnp import MAD_SIGMA, PnPInit, shaft_keypoints
from surgcalib.data.stereo import StereoCamera
from surgcalib.errors import ShapeError

MIN_POINTS = 10
"""Points (pivots and tip midpoints labelled in both views) a depth scale needs; with fewer, none is applied."""
_PIVOT, _TIPS = 2, (3, 4)  # 0-based model indices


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
        """``[N, 2, 3]`` the jaw pivot and the tips' midpoint triangulated in the left camera from both
        views' labels (m; NaN where not labelled in both)."""
        from surgcalib.calib.stereo import triangulated_keypoints

        tri = triangulated_keypoints(self.camera, np.asarray(kp_left, np.float64), np.asarray(self.kp, np.float64))
        return np.stack([tri[:, _PIVOT], tri[:, list(_TIPS)].mean(1)], axis=1)


@dataclass(frozen=True)
class DepthScale:
    """Result of :func:`depth_scale`.

    Attributes:
        scale: the factor on every pose's distance (1.0: not applied).
        n_points: points that measured it.
        se: its standard error (robust: 1.4826 · MAD / sqrt(n); NaN when not measured).
        applied: ``scale`` was measured by at least :data:`MIN_POINTS` points.
        compared: the poses were compared with triangulated labels at all (False: no right view to do so).
    """

    scale: float = 1.0
    n_points: int = 0
    se: float = float("nan")
    applied: bool = False
    compared: bool = False

    @property
    def reason(self) -> str:
        """What was done, in words (for ``calibration.json`` and the summary page)."""
        if self.applied:
            return (f"scale {self.scale:.4f} ± {self.se:.4f} from {self.n_points} points labelled in both views: "
                    "the initial poses moved along their viewing rays to where the labels triangulate")
        if self.compared:
            return (f"not applied: {self.n_points} points (the jaw pivot, the tips' midpoint) labelled in both views "
                    f"on initialised frames, need {MIN_POINTS}: the initial depth is the left view's alone")
        return "not measured (no right keypoints, or stereo.init off)"

    def to_dict(self) -> dict:
        return {"scale": self.scale, "points": self.n_points, "se": self.se, "applied": self.applied,
                "reason": self.reason}


def convention_free_points(psm, init: PnPInit) -> np.ndarray:
    """``[N, 2, 3]`` the jaw pivot and the tips' midpoint of each pose of ``init`` in the left camera
    (NaN where the frame is not ok)."""
    out = np.full((len(init.ok), 2, 3), np.nan)
    ok = init.ok
    if ok.any():
        model = shaft_keypoints(psm, init.alpha[ok], init.theta_l[ok], init.theta_r[ok])  # [n, 7, 3]
        pts = np.stack([model[:, _PIVOT], model[:, list(_TIPS)].mean(1)], axis=1)
        T = init.T_cam_shaft[ok]
        out[ok] = np.einsum("nij,nkj->nki", T[:, :3, :3], pts) + T[:, None, :3, 3]
    return out


def depth_scale(posed: np.ndarray, triangulated: np.ndarray) -> DepthScale:
    """The common factor between where the poses put points along their rays and where they triangulate.

    Args:
        posed: ``[N, P, 3]`` points under the poses (left camera, m; NaN: none).
        triangulated: ``[N, P, 3]`` the same points triangulated from both views (NaN: not labelled in both).
    """
    posed, tri = np.asarray(posed, np.float64), np.asarray(triangulated, np.float64)
    if posed.shape != tri.shape:
        raise ShapeError(f"depth scale: posed {list(posed.shape)} and triangulated {list(tri.shape)} differ")
    d = np.linalg.norm(posed, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = (tri * posed).sum(-1) / d ** 2  # the triangulated point's distance along the posed ray, over |posed|
    ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
    if len(ratio) < MIN_POINTS:
        return DepthScale(n_points=len(ratio), compared=True)
    s = float(np.median(ratio))
    se = float(MAD_SIGMA * np.median(np.abs(ratio - s)) / np.sqrt(len(ratio)))
    return DepthScale(s, len(ratio), se, True, compared=True)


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
