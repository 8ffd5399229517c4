"""The state of one arm's calibration: what its stages read (:class:`ArmContext`) and produce
(:class:`ArmState`, what a checkpoint stores)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.handeye import HandEyeFit
from surgcalib.calib.pnp import PnPInit
from surgcalib.calib.problem import ArmProblem
from surgcalib.calib.rcm import RCMEstimate
from surgcalib.calib.stereo import StereoInputs
from surgcalib.kinematics import PSM


@dataclass
class ArmInputs:
    """One arm's inputs on the frames of the recording (all ``[F, ...]``, F = recording frames).

    ``kp``: ``[F, 7, 2]`` this arm's keypoints 1..7 (left camera, working size, undistorted).
    """

    arm: str
    joints: np.ndarray
    jaw: np.ndarray | None
    cp: np.ndarray
    valid: np.ndarray
    kp: np.ndarray


@dataclass
class ArmContext:
    """What the stages of one arm read; ``frames`` are recording indices with valid kinematics; ``stereo``:
    the right view's inputs when the calibration uses both views (None: left only)."""

    recording: Any
    inputs: ArmInputs
    frames: np.ndarray
    cfg: CalibConfig
    psm: PSM
    K_work: np.ndarray
    work_size: tuple[int, int]
    model: Any = None
    mask_fn: Callable[[int], np.ndarray | None] | None = None
    device: str = "cpu"
    stereo: StereoInputs | None = None
    _problem: ArmProblem | None = None

    @property
    def jaw(self) -> np.ndarray | None:
        return None if self.inputs.jaw is None else self.inputs.jaw[self.frames]

    @property
    def p_base(self) -> np.ndarray:
        """``[N, 3]`` reported jaw pivots (measured_cp origins) of the frames."""
        return self.inputs.cp[self.frames][:, :3, 3]

    def right_keypoints(self) -> np.ndarray | None:
        """``[N, 7, 2]`` this arm's right keypoints of the frames (working size; None: no right keypoints)."""
        if self.stereo is None or self.stereo.kp is None:
            return None
        ids = [i - 1 for i in self.recording.keypoint_ids(self.inputs.arm)]
        return np.asarray(self.stereo.kp, np.float64)[self.frames][:, ids]

    def right_labels(self):
        """The right view for the kinematic initialisation (:class:`~surgcalib.calib.stereo_init.RightLabels`),
        or None (no right keypoints, or ``stereo.init`` off)."""
        kp = self.right_keypoints()
        if kp is None or not self.cfg.stereo.init:
            return None
        from surgcalib.calib.stereo_init import RightLabels

        return RightLabels(kp, self.stereo.camera)

    def use_jaw_length(self, length: float | None) -> None:
        """Use kinematics whose jaw tips sit ``length`` m from the pivot (None: the model's own)."""
        from surgcalib.calib.jaw_length import with_jaw_length

        if length is not None:
            self.psm = with_jaw_length(self.psm, length)

    def axes_base(self) -> np.ndarray | None:
        """``[N, 3, 3]`` the reported shaft frames' axes (rows x, y, z) in the arm's reported frame (None: not used)."""
        if not (self.cfg.handeye.frame_axes and self.cfg.method == "surgcalib"):
            return None
        from surgcalib.calib.reported import shaft_axes

        return shaft_axes(self.psm, self.inputs.cp[self.frames], self.inputs.joints[self.frames], self.jaw)


@dataclass
class ArmState:
    """What the stages of one arm have produced so far (checkpointed after each stage)."""

    done: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    init: PnPInit | None = None
    init_summary: dict[str, Any] = field(default_factory=dict)
    jaw_length: float | None = None
    x: torch.Tensor | None = None
    epoch: int = 0
    adam: dict | None = None
    rcm: dict[str, RCMEstimate] = field(default_factory=dict)
    shaft: dict[str, np.ndarray] = field(default_factory=dict)
    pivots: dict[str, np.ndarray] = field(default_factory=dict)
    history: dict[str, list] = field(default_factory=dict)
    iterations: np.ndarray | None = None
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    overlays: dict[int, np.ndarray] = field(default_factory=dict)
    renders: int = 0
    fit: HandEyeFit | None = None
    candidate: Any = None
    """The estimate ``fit`` was fitted on (:class:`surgcalib.calib.select.Candidate`), for the uncertainty."""
    selection: dict[str, Any] = field(default_factory=dict)
    uncertainty: Any = None
    """The bootstrap of the hand-eye fit (:class:`surgcalib.calib.uncertainty.Uncertainty`), or None."""

    @property
    def used(self) -> np.ndarray:
        return self.init.ok

    def p_cam(self) -> np.ndarray:
        """``[N, 3]`` the current jaw-pivot estimate of every frame in the camera (NaN where unused)."""
        return self._pivots("phase2" if "phase2" in self.pivots else "init")

    def _pivots(self, stage: str) -> np.ndarray:
        out = np.full((len(self.init.ok), 3), np.nan)
        out[self.used] = self.pivots[stage]
        return out

    def axes_cam(self, stage: str) -> np.ndarray:
        """``[N, 3, 3]`` the shaft frames' axes (rows x, y, z) in the camera after ``stage`` (NaN where unused)."""
        out = np.full((len(self.init.ok), 3, 3), np.nan)
        out[self.used] = np.swapaxes(self.shaft[stage][:, :3, :3], 1, 2)
        return out
