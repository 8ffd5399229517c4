"""The uncertainty of ``T_cam_base``: a moving-block bootstrap over the frames of the hand-eye fit, plus the
spread of its fits on disjoint segments of the recording.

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
the replicates' magnitudes. The predicted tip error is the displacement a replicate's 6-vector implies for
each reported position of the fit (to first order in the rotation), RMS and 95 % quantile over replicates
and frames.

What resampling cannot see: an error shared by a stretch of the trajectory longer than any block, e.g. the
kinematic error's dependence on the pose (the best rigid map of one part of the workspace is not that of
another) or a depth bias along the viewing ray that drifts with the instrument's pose. Every replicate
contains most of the same frames and so the same error, and the bootstrap interval is too narrow. The
recording measures this term itself: it is cut into ``segments`` disjoint contiguous parts, each part is
fitted on its own, and the spread of these fits about the full fit (the sample covariance of their
6-vectors, ``S``) is what the map changes by when the trajectory changes. Part of that spread is each
segment's own estimation noise (fewer frames, a smaller workspace), which the bootstrap already accounts
for; each segment is bootstrapped too, and only the share of ``S`` (per 3-block, rotation and
translation) their mean own covariance does not explain is kept. The claimed spread adds ``scale²`` times
that excess to the bootstrap's: each replicate's 6-vector is the bootstrap's plus an independent Gaussian
draw of that covariance (``systematic``). How a segment's excess disagreement translates into the error
against the map of a whole, different workspace is not derivable from one recording, so ``scale`` is a
calibrated constant, chosen on twin seeds (``UncertaintyConfig.scale``, benchmarks/results/uncertainty/),
as is ``inflation``, a factor on the bootstrap's replicates for the correlated per-frame error that
neither blocks nor segments resolve in a short recording.
An error common to every frame alike (a constant depth bias) moves every segment together and stays
unseen by both.

The third term, ``shared``, stands for that: an error shared by the whole recording (the instrument
model's mismatch with the real one, which moves every pivot along its ray alike; the kinematic error over
this one workspace; the roll joint's offset in the reported shaft frames), which the fit turns into an
error of ``T_cam_base`` as it would a rigid displacement of everything it fits. Its three sizes are
calibrated constants (:class:`SharedError`): ``offset`` (mm per axis), by which the centroid moves;
``warp`` (mm per axis at the pivots), a shared non-rigid displacement whose rotation has the covariance of
a rigid fit of a *single* frame with that noise, ``(M_p / warp² + M_a / axis²)⁻¹`` with
``M_p = mean w [l]ₓᵀ[l]ₓ`` over the inliers' levers ``l`` from the centroid and ``M_a = mean w [d]ₓᵀ[d]ₓ``
over the frame axes ``d`` where the fit used them (camera frame); and ``axis`` (deg), the axes' own shared
error. One frame, because the same error on every frame does not average out over ``N`` of them: a
compact or thin workspace (short levers) gets the wide rotation interval it deserves, a large one a
narrow one, and where the axes fix the rotation their shared error bounds it. The sizes are chosen on
twin seeds with model and kinematic variation, like ``scale``
(docs/decisions/0013-uncertainty-shared-error.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from surgcalib.calib.handeye import FrameAxes, HandEyeFit, fit_hand_eye
from surgcalib.errors import DataError, SurgcalibError
from surgcalib.geometry.se3 import hat, so3_log

#: Confidence levels of the intervals: "1-sigma" (68.27 %) and 95 %.
LEVELS = {"1sigma": 0.6827, "95": 0.95}


@dataclass(frozen=True)
class SharedError:
    """The sizes of the error every frame of a recording shares (module docstring): ``offset_mm`` (mm per axis)
    moves the workspace centroid, ``warp_mm`` (mm per axis at the pivots) turns the fit through the
    workspace's levers, ``axis_deg`` (deg) turns the frame axes where the fit used them."""

    offset_mm: float = 0.0
    warp_mm: float = 0.0
    axis_deg: float = 0.0

    @property
    def any(self) -> bool:
        return self.offset_mm > 0 or self.warp_mm > 0

    def to_dict(self) -> dict[str, float]:
        return {"offset_mm": self.offset_mm, "warp_mm": self.warp_mm, "axis_deg": self.axis_deg}

    def __str__(self) -> str:
        return (f"{self.offset_mm:g} mm at the centroid, {self.warp_mm:g} mm of warp at the pivots, "
                f"{self.axis_deg:g} deg on the axes")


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
    """The account of one arm's ``T_cam_base``: bootstrap, the segments' systematic term and the shared term
    (module docstring).

    Attributes:
        T_cam_base: ``[4, 4]`` the estimate the replicates are compared with (m).
        centroid_base: ``[3]`` the workspace centroid (m, reported frame).
        points_base: ``[n, 3]`` the fit's inlier reported positions (m), where the tip error is predicted.
        boot: ``[B, 6]`` per bootstrap replicate, rotation vector (rad) and centroid displacement (m), camera frame.
        segment_deltas: ``[K, 6]`` the same 6-vector of each segment's own fit (K segments that could be fitted).
        segment_noise: ``[6, 6]`` the segments' mean own bootstrap covariance (their estimation noise).
        draws: ``[B, K]`` standard normal draws that turn the segments' spread into the systematic term.
        normals: ``([3, 3], [3, 3])`` ``M_p`` (m²) and ``M_a`` (zero where the fit used no axes), camera frame.
        shared_draws: ``[B, 6]`` standard normal draws of the shared term.
        scale: the systematic term's calibrated factor; inflation: the bootstrap's; shared: the shared
        term's sizes;
        n_boot, block, segments, seed: the settings; failed: replicates whose fit failed (too few frames);
        problem: what was resampled.
    """

    T_cam_base: np.ndarray
    centroid_base: np.ndarray
    points_base: np.ndarray
    boot: np.ndarray
    segment_deltas: np.ndarray
    segment_noise: np.ndarray
    draws: np.ndarray
    normals: tuple[np.ndarray, np.ndarray]
    shared_draws: np.ndarray
    scale: float
    inflation: float
    shared: SharedError
    n_boot: int
    block: int
    segments: int
    seed: int
    failed: int = 0
    seconds: float = 0.0
    problem: HandEyeProblem | None = None

    def with_scale(self, scale: float, inflation: float = 1.0, shared: SharedError | None = None) -> Uncertainty:
        """The same bootstrap and segment fits with other calibrated factors (no refit; None: no shared term)."""
        return replace(self, scale=float(scale), inflation=float(inflation), shared=shared or SharedError())

    def _excess(self) -> np.ndarray:
        """``[6]`` per component, ``sqrt(f)`` of its 3-block: the share ``f = 1 − tr(noise) / tr(S)`` (>= 0) of
        the segments' spread ``S`` that their own estimation noise does not explain."""
        k = len(self.segment_deltas)
        if k < 2 or self.scale == 0:
            return np.zeros(6)
        S = np.diag(self.segment_deltas.T @ self.segment_deltas) / (k - 1)
        out = []
        for sl in (slice(0, 3), slice(3, 6)):
            f = 1.0 - np.trace(self.segment_noise[sl, sl]) / max(S[sl].sum(), 1e-300)
            out += [np.sqrt(max(f, 0.0))] * 3
        return np.asarray(out)

    @property
    def systematic(self) -> np.ndarray:
        """``[6, 6]`` the systematic term: ``scale² · F S F``, S the segment fits' covariance about the full fit
        and F the diagonal of :meth:`_excess` (zero with fewer than 2 segments)."""
        k = len(self.segment_deltas)
        if k < 2:
            return np.zeros((6, 6))
        F = self._excess()
        return self.scale ** 2 * np.outer(F, F) * (self.segment_deltas.T @ self.segment_deltas) / (k - 1)

    @property
    def shared_covariance(self) -> np.ndarray:
        """``[6, 6]`` the shared term's covariance: ``(M_p / warp² + M_a / axis²)⁻¹`` for the rotation vector
        (zero when ``warp`` is), ``offset² I`` for the centroid (module docstring)."""
        out = np.zeros((6, 6))
        warp = self.shared.warp_mm * 1e-3
        if warp > 0:
            info = self.normals[0] / warp ** 2
            if self.shared.axis_deg > 0:
                info = info + self.normals[1] / np.radians(self.shared.axis_deg) ** 2
            out[:3, :3] = floored_inverse(info, (LEVER_FLOOR_M / warp) ** 2)
        out[3:, 3:] = (self.shared.offset_mm * 1e-3) ** 2 * np.eye(3)
        return out

    @property
    def deltas(self) -> np.ndarray:
        """``[B, 6]`` the claimed spread: each bootstrap replicate times ``inflation`` plus its draws of the
        systematic and the shared terms."""
        out = self.inflation * self.boot
        k = len(self.segment_deltas)
        if k >= 2 and self.scale != 0:
            out = out + self.scale * (self.draws @ self.segment_deltas) * self._excess() / np.sqrt(k - 1)
        if self.shared.any:
            w, V = np.linalg.eigh(self.shared_covariance)
            out = out + (self.shared_draws * np.sqrt(np.clip(w, 0.0, None))) @ V.T
        return out

    @property
    def tip_mm(self) -> np.ndarray:
        """``[B, n]`` per replicate, the displacement (mm) of each inlier's reported position: ``w × (q − c) + t``
        for the replicate's rotation vector ``w`` and centroid displacement ``t``, ``q`` the point in the camera."""
        R = self.T_cam_base[:3, :3]
        lever = (self.points_base - self.centroid_base) @ R.T
        d = self.deltas
        return np.linalg.norm(np.cross(d[:, None, :3], lever[None]) + d[:, None, 3:], axis=2) * 1e3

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
        tip = self.tip_mm
        return float(np.sqrt(np.mean(tip ** 2))) if level is None else float(np.quantile(tip, level))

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
        segments = (f", plus {self.scale:g}^2 x the excess covariance of {self.segments} disjoint segments' own "
                    "fits") if self.scale else ""
        return {"method": f"moving-block bootstrap over frames of the hand-eye fit (blocks of {self.block}) times "
                          f"{self.inflation:g}{segments}, plus an error every frame shares ({self.shared})",
                "n_boot": self.n_boot, "block": self.block, "segments": self.segments,
                "segments_fitted": len(self.segment_deltas), "scale": self.scale, "inflation": self.inflation,
                "shared": self.shared.to_dict(), "shared_covariance": self.shared_covariance.tolist(),
                "seed": self.seed,
                "failed": self.failed, "centroid_base_m": self.centroid_base.tolist(), "centroid_cam_m": c_cam.tolist(),
                "covariance": self.covariance.tolist(), "systematic_covariance": self.systematic.tolist(),
                "bootstrap_covariance": np.cov(self.boot, rowvar=False).tolist(),
                "covariance_units": "rotation vector (rad), centroid displacement (m), camera frame",
                "rotation_deg": {k: self.rotation_deg(v) for k, v in LEVELS.items()},
                "translation_mm": {k: self.translation_mm(v) for k, v in LEVELS.items()},
                "tip_error_mm": {"rms": self.tip_error_mm(), "95": self.tip_error_mm(0.95)},
                "seconds": self.seconds}


def delta(T: np.ndarray, T_ref: np.ndarray, centroid: np.ndarray) -> np.ndarray:
    """``[6]`` rotation vector of ``R R_refᵀ`` (rad) and ``T c − T_ref c`` (m), both in the camera frame."""
    w = so3_log(torch.as_tensor(T[:3, :3] @ T_ref[:3, :3].T)).numpy()
    return np.concatenate([w, (T[:3, :3] - T_ref[:3, :3]) @ centroid + T[:3, 3] - T_ref[:3, 3]])


#: The shortest lever (m) a rotation is credited with: a workspace under ~1 mm across in some direction, with
#: no axes to fix the rotation about it, gets the rotation variance of a 1 mm lever there, not an infinite one.
LEVER_FLOOR_M = 1e-3


def normal_matrices(problem: HandEyeProblem, fit: HandEyeFit, centroid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(M_p [3, 3] m², M_a [3, 3])`` in the camera frame: the weighted means over the inliers of
    ``[l]ₓᵀ[l]ₓ``, ``l = R (p − c)`` their levers from the centroid ``c``, and of ``[d]ₓᵀ[d]ₓ`` over the frame
    axes ``d`` the fit used (their mean over axis kinds; zero where it used none)."""
    def mean_normal(w: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The ``w``-weighted mean of ``[v]ₓᵀ[v]ₓ`` over the rows of ``v [n, 3]``."""
        X = hat(v)
        return np.einsum("n,nji,njk->ik", w, X, X) / max(float(w.sum()), 1e-300)

    inl = np.asarray(fit.inliers, bool)
    R = np.asarray(fit.T_cam_base, dtype=np.float64)[:3, :3]
    w = np.ones(len(inl)) if problem.weights is None else np.asarray(problem.weights, dtype=np.float64)
    w = w[inl]
    Mp = mean_normal(w, (problem.p_base[inl] - centroid) @ R.T)
    Ma = np.zeros((3, 3))
    kinds = len(fit.axis_weights) if problem.axes is not None else 0
    for k in range(kinds):
        d = problem.axes.base[inl, k] @ R.T
        has = np.isfinite(d).all(axis=1) & np.isfinite(problem.axes.cam[inl, k]).all(axis=1)
        if has.any():
            Ma += mean_normal(w[has], d[has]) / kinds
    return Mp, Ma


def floored_inverse(info: np.ndarray, floor: float) -> np.ndarray:
    """``info⁻¹`` of a symmetric information matrix, its eigenvalues floored at ``floor``."""
    w, V = np.linalg.eigh(0.5 * (info + info.T))
    return (V / np.maximum(w, floor)) @ V.T


def block_indices(n: int, block: int, rng: np.random.Generator) -> np.ndarray:
    """``[n]`` frame indices of one moving-block resample: contiguous runs of ``block`` frames with
    uniformly drawn starts, concatenated and cut to ``n``."""
    block = int(min(max(block, 1), n))
    starts = rng.integers(0, n - block + 1, size=-(-n // block))
    return (starts[:, None] + np.arange(block)[None]).ravel()[:n]


def replicate_deltas(problem: HandEyeProblem, frames: np.ndarray, T: np.ndarray, centroid: np.ndarray,
                     n_boot: int, block: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """``([B, 6], failed)``: the 6-vectors against ``T`` of ``n_boot`` moving-block resamples of ``frames``."""
    out, failed = [], 0
    for _ in range(n_boot):
        try:
            Tb = problem.fit(frames[block_indices(len(frames), block, rng)]).T_cam_base
        except SurgcalibError:  # a resample with fewer than 3 usable or non-collinear frames
            failed += 1
            continue
        out.append(delta(Tb, T, centroid))
    return np.asarray(out).reshape(-1, 6), failed


def segment_fits(problem: HandEyeProblem, centroid: np.ndarray, segments: int, n_boot: int, block: int,
                 rng: np.random.Generator, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``([K, 6], [6, 6])``: the 6-vector (:func:`delta`) against ``T`` of each of ``segments`` disjoint
    contiguous parts of the recording fitted on its own (parts with too few usable frames are left out),
    and the mean of their own bootstrap covariances (``n_boot`` resamples each): the spread their
    estimation noise alone would give."""
    edges = np.linspace(0, len(problem.p_base), segments + 1).round().astype(int)
    out, noise = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        frames = np.arange(a, b)
        try:
            Tk = problem.fit(frames).T_cam_base
        except SurgcalibError:  # a part with fewer than 3 usable or non-collinear frames
            continue
        out.append(delta(Tk, T, centroid))
        reps, _ = replicate_deltas(problem, frames, Tk, centroid, n_boot, block, rng)
        if len(reps) > 1:
            noise.append(np.cov(reps, rowvar=False))
    return np.asarray(out).reshape(-1, 6), np.mean(noise, axis=0) if noise else np.zeros((6, 6))


def bootstrap(problem: HandEyeProblem, fit: HandEyeFit, n_boot: int = 200, block: int = 5,
              seed: int = 0, segments: int = 3, scale: float = 0.0, inflation: float = 1.0,
              shared: SharedError | None = None) -> Uncertainty:
    """The moving-block bootstrap of ``problem`` around its fit ``fit``, with the systematic term of
    ``segments`` disjoint parts at factor ``scale``, the bootstrap's spread times ``inflation`` and the
    shared term of sizes ``shared`` (module docstring; None: none).

    Raises:
        DataError: fewer than 10 replicates could be fitted.
    """
    t0 = time.process_time()
    T = np.asarray(fit.T_cam_base, dtype=np.float64)
    pts = problem.p_base[fit.inliers]
    c = pts.mean(axis=0)
    rng = np.random.default_rng(seed)
    boot, failed = replicate_deltas(problem, np.arange(len(problem.p_base)), T, c, n_boot, block, rng)
    if len(boot) < 10:
        raise DataError(f"bootstrap: only {len(boot)} of {n_boot} resamples could be fitted")
    seg, noise = segment_fits(problem, c, segments, max(n_boot // max(segments, 1), 10), block, rng, T)
    draws = rng.standard_normal((len(boot), len(seg)))
    shared_draws = rng.standard_normal((len(boot), 6))
    return Uncertainty(T, c, pts, boot, seg, noise, draws, normal_matrices(problem, fit, c), shared_draws,
                       float(scale), float(inflation), shared or SharedError(), n_boot,
                       int(block), int(segments), int(seed), failed, time.process_time() - t0, problem)
