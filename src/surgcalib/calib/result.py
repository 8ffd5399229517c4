"""What a calibration returns: :class:`ArmResult` per arm and :class:`CalibrationResult` for the run."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.handeye import HandEyeFit
from surgcalib.calib.pnp import PnPInit
from surgcalib.calib.rcm import RCMEstimate
from surgcalib.calib.uncertainty import Uncertainty
from surgcalib.data.calibration_file import Calibration


@dataclass
class ArmResult:
    """Everything :func:`~surgcalib.calib.calibrate` found for one arm.

    Attributes:
        T_cam_base: ``[4, 4]`` (m), reported frame -> left OpenCV camera.
        frames: ``[N]`` the recording frames that were tried.
        init: the initialisation on those frames.
        init_summary: what the initialisation decided (insertion correction, rounds), JSON-ready.
        used: ``[N]`` frames that entered the optimisation (initialisation succeeded).
        p_cam: ``[N, 3]`` refined (or initial, for pnp-kabsch) jaw-pivot positions in the camera (NaN if unused).
        p_base: ``[N, 3]`` reported jaw-pivot positions (measured_cp origins).
        fit: the hand-eye fit (residuals, inliers over the N frames).
        rcm: stage -> :class:`RCMEstimate` ("init", "phase1", "phase2_frozen", "phase2").
        shaft: stage -> ``[n_used, 4, 4]`` T_cam_shaft after that stage.
        pivots: stage -> ``[n_used, 3]`` jaw-pivot positions in the camera after that stage.
        terms: final per-frame loss terms and IoU over the used frames.
        history: phase -> per-epoch/iteration records; ``iterations``: phase-2 iterations per used frame.
        timings: stage -> seconds; ``renders``: number of frame renders.
        overlays: frame -> rendered alpha at the final pose (a few frames, for the diagnostics).
        selection: which estimate was returned and why (:mod:`surgcalib.calib.select`), JSON-ready.
        uncertainty: the bootstrap of the hand-eye fit (:mod:`surgcalib.calib.uncertainty`), or None.
    """

    arm: str
    T_cam_base: np.ndarray
    frames: np.ndarray
    init: PnPInit
    used: np.ndarray
    p_cam: np.ndarray
    p_base: np.ndarray
    fit: HandEyeFit
    init_summary: dict[str, Any] = field(default_factory=dict)
    rcm: dict[str, RCMEstimate] = field(default_factory=dict)
    shaft: dict[str, np.ndarray] = field(default_factory=dict)
    pivots: dict[str, np.ndarray] = field(default_factory=dict)
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    history: dict[str, list] = field(default_factory=dict)
    iterations: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)
    renders: int = 0
    overlays: dict[int, np.ndarray] = field(default_factory=dict)
    selection: dict[str, Any] = field(default_factory=dict)
    uncertainty: Uncertainty | None = None


@dataclass
class CalibrationResult:
    """The result of :func:`~surgcalib.calib.calibrate`: per-arm results plus what the run used."""

    arms: dict[str, ArmResult]
    config: CalibConfig
    keypoint_source: str
    mask_source: str
    camera: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    """arm -> why it could not be calibrated (it is left out of the calibration)."""

    def to_calibration(self) -> Calibration:
        """The ``calibration.json`` content (docs/calibration-format.md)."""
        cal = Calibration.from_transforms({a: r.T_cam_base for a, r in self.arms.items()},
                                          method=self.config.method,
                                          keypoints=self.keypoint_source, masks=self.mask_source)
        cal.extra["init"] = self.config.init_method
        if self.failed:
            cal.extra["failed_arms"] = dict(self.failed)
        for name, r in self.arms.items():
            extra = cal.arms[name].extra
            extra["n_frames_tried"] = int(len(r.frames))
            extra["n_frames_used"] = int(r.used.sum())
            extra["n_frames_inliers"] = int(r.fit.inliers.sum())
            extra["pnp_failures"] = dict(r.init.failures)
            extra.update(r.init_summary)
            extra["kabsch_rms_mm"] = r.fit.rms * 1e3
            extra["inlier_spread_mm"] = (r.fit.spread * 1e3).tolist()
            extra["well_posed"] = r.fit.well_posed
            if "phase2" in r.rcm:
                extra["rcm_cam"] = r.rcm["phase2"].point.tolist()
            if r.selection:
                extra["selection"] = r.selection
            if r.uncertainty is not None:
                extra["uncertainty"] = r.uncertainty.to_dict()
        cal.camera = self.camera
        return cal
