"""The uncertainty of ``T_cam_base``: a moving-block bootstrap over the frames of the hand-eye fit.

The per-frame refinements are the expensive part of a calibration; the hand-eye fit that turns them into
``T_cam_base`` is milliseconds. So the bootstrap resamples the frames' camera-side pivots (and shaft axes,
weights, flags) and re-runs only the robust hand-eye fit, outlier rule included, ``n_boot`` times.

Frames along a trajectory are not independent: neighbouring frames share their pose-dependent kinematic
error and their model-to-image mismatch. Resampling single frames would treat 60 correlated frames as 60
independent ones and give intervals that are too narrow; the bootstrap therefore draws contiguous blocks of
``block`` frames (a moving-block bootstrap), which keeps the correlation within a block.

Each replicate ``T_b`` is compared with the estimate ``T`` as a 6-vector in the camera frame: the rotation
vector of ``R_b Rᵀ`` and the displacement ``T_b c − T c`` of the **workspace centroid** ``c`` (the mean
reported position of the fit's inliers; the reference frame's origin is far away, where a rotation error
becomes a meaningless translation). From the replicates: the 6x6 covariance, and intervals on the
rotation angle (deg) and the centroid's displacement (mm) at 68.3 % ("1-sigma") and 95 %, the quantiles of
the replicates' magnitudes. The predicted tip error is the displacement ``(T_b − T) p_n`` of the reported
positions of the fit, RMS and 95 % quantile over replicates and frames.

What resampling cannot see: an error common to every frame of the recording, e.g. a depth bias along the
viewing ray from an instrument model of the wrong size, moves every pivot together and no replicate
differs in it. The intervals are the estimation error of this fit given its per-frame poses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from surgcalib.calib.handeye import FrameAxes, HandEyeFit, fit_hand_eye
from surgcalib.errors import DataError
from surgcalib.geometry.se3 import so3_log

#: Confidence levels of the intervals: "1-sigma" (68.27 %) and 95 %.
LEVELS = {"1sigma": 0.6827, "95": 0.95}


@dataclass
class HandEyeProblem:
    """The inputs of one hand-eye fit (:func:`~surgcalib.calib.handeye.fit_hand_eye`), over ``N`` frames in
    recording order, so that it can be re-run on resampled frames."""

    p_base: np.ndarray
    p_cam: np.ndarray
    candidates: np.ndarray
    weights: np.ndarray | None = None
    axes: FrameAxes | None = None
    mad_k: float = 3.0

    def fit(self, idx: np.ndarray | None = None) -> HandEyeFit:
        """The fit on frames ``idx`` (repeats allowed; None: every frame).

        Without frame axes the fit is given zero axis terms: the same weighted closed form and outlier rule
        in numpy, without a torch call per replicate (hundreds of them).
        """
        if idx is None:
            idx = np.arange(len(self.p_base))
        if self.axes is None:
            none = np.zeros((len(idx), 0, 3))
            axes = FrameAxes(none, none)
        else:
            axes = FrameAxes(self.axes.base[idx], self.axes.cam[idx])
        return fit_hand_eye(self.p_base[idx], self.p_cam[idx], candidates=self.candidates[idx],
                            weights=None if self.weights is None else self.weights[idx], mad_k=self.mad_k,
                            context="bootstrap hand-eye", axes=axes)


@dataclass
class Uncertainty:
    """The bootstrap's account of one arm's ``T_cam_base`` (module docstring).

    Attributes:
        T_cam_base: ``[4, 4]`` the estimate the replicates are compared with (m).
        centroid_base: ``[3]`` the workspace centroid (m, reported frame).
        deltas: ``[B, 6]`` per replicate, rotation vector (rad) and centroid displacement (m), camera frame.
        tip_mm: ``[B, n]`` per replicate, the displacement (mm) of each inlier's reported position.
        n_boot, block, seed: the settings; ``failed``: replicates whose fit failed (too few frames).
        problem: what was resampled, so the bootstrap can be re-run with other settings.
    """

    T_cam_base: np.ndarray
    centroid_base: np.ndarray
    deltas: np.ndarray
    tip_mm: np.ndarray
    n_boot: int
    block: int
    seed: int
    failed: int = 0
    seconds: float = 0.0
    problem: HandEyeProblem | None = None

    @property
    def covariance(self) -> np.ndarray:
        """``[6, 6]`` covariance of (rotation vector rad, centroid displacement m) in the camera frame."""
        return np.cov(self.deltas, rowvar=False)

    def rotation_deg(self, level: float) -> float:
        """Rotation angle (deg) the estimate is within at confidence ``level``."""
        return float(np.degrees(np.quantile(np.linalg.norm(self.deltas[:, :3], axis=1), level)))

    def translation_mm(self, level: float) -> float:
        """Displacement (mm) of the workspace centroid the estimate is within at confidence ``level``."""
        return float(np.quantile(np.linalg.norm(self.deltas[:, 3:], axis=1), level) * 1e3)

    def tip_error_mm(self, level: float | None = None) -> float:
        """Predicted tip error (mm) from the calibration alone: RMS over replicates and frames (``level``
        None) or the quantile ``level`` of the displacements."""
        if level is None:
            return float(np.sqrt(np.mean(self.tip_mm ** 2)))
        return float(np.quantile(self.tip_mm, level))

    def error(self, T: np.ndarray) -> tuple[float, float]:
        """``(rotation deg, centroid displacement mm)`` of ``T`` against the estimate."""
        d = delta(T, self.T_cam_base, self.centroid_base)
        return float(np.degrees(np.linalg.norm(d[:3]))), float(np.linalg.norm(d[3:]) * 1e3)

    def contains(self, T: np.ndarray, level: float = 0.95) -> tuple[bool, bool]:
        """Whether ``T`` lies inside the ``level`` interval: ``(rotation, translation)``."""
        rot, trans = self.error(T)
        return rot <= self.rotation_deg(level), trans <= self.translation_mm(level)

    def to_dict(self) -> dict[str, Any]:
        """The ``uncertainty`` entry of ``calibration.json`` (docs/calibration-format.md)."""
        c_cam = self.T_cam_base[:3, :3] @ self.centroid_base + self.T_cam_base[:3, 3]
        return {"method": f"moving-block bootstrap over frames of the hand-eye fit (blocks of {self.block})",
                "n_boot": self.n_boot, "block": self.block, "seed": self.seed, "failed": self.failed,
                "centroid_base_m": self.centroid_base.tolist(), "centroid_cam_m": c_cam.tolist(),
                "covariance": self.covariance.tolist(),
                "covariance_units": "rotation vector (rad), centroid displacement (m), camera frame",
                "rotation_deg": {k: self.rotation_deg(v) for k, v in LEVELS.items()},
                "translation_mm": {k: self.translation_mm(v) for k, v in LEVELS.items()},
                "tip_error_mm": {"rms": self.tip_error_mm(), "95": self.tip_error_mm(0.95)},
                "seconds": self.seconds}


def delta(T: np.ndarray, T_ref: np.ndarray, centroid: np.ndarray) -> np.ndarray:
    """``[6]`` rotation vector of ``R R_refᵀ`` (rad) and ``T c − T_ref c`` (m), both in the camera frame."""
    w = so3_log(torch.as_tensor(T[:3, :3] @ T_ref[:3, :3].T)).numpy()
    return np.concatenate([w, (T[:3, :3] - T_ref[:3, :3]) @ centroid + T[:3, 3] - T_ref[:3, 3]])


def block_indices(n: int, block: int, rng: np.random.Generator) -> np.ndarray:
    """``[n]`` frame indices of one moving-block resample: contiguous runs of ``block`` frames with
    uniformly drawn starts, concatenated and cut to ``n``."""
    block = int(min(max(block, 1), n))
    starts = rng.integers(0, n - block + 1, size=-(-n // block))
    return (starts[:, None] + np.arange(block)[None]).ravel()[:n]


def bootstrap(problem: HandEyeProblem, fit: HandEyeFit, n_boot: int = 200, block: int = 5,
              seed: int = 0) -> Uncertainty:
    """The moving-block bootstrap of ``problem`` around its fit ``fit`` (module docstring).

    Raises:
        DataError: fewer than 10 replicates could be fitted.
    """
    import time

    t0 = time.perf_counter()
    T = np.asarray(fit.T_cam_base, dtype=np.float64)
    c = problem.p_base[fit.inliers].mean(axis=0)
    pts = problem.p_base[fit.inliers]
    rng = np.random.default_rng(seed)
    deltas, tips, failed = [], [], 0
    for _ in range(n_boot):
        try:
            Tb = problem.fit(block_indices(len(problem.p_base), block, rng)).T_cam_base
        except DataError:  # a resample with fewer than 3 usable frames
            failed += 1
            continue
        deltas.append(delta(Tb, T, c))
        tips.append(np.linalg.norm(pts @ (Tb[:3, :3] - T[:3, :3]).T + Tb[:3, 3] - T[:3, 3], axis=1) * 1e3)
    if len(deltas) < 10:
        raise DataError(f"bootstrap: only {len(deltas)} of {n_boot} resamples could be fitted")
    return Uncertainty(T, c, np.asarray(deltas), np.asarray(tips), n_boot, int(block), int(seed), failed,
                       time.perf_counter() - t0, problem)
