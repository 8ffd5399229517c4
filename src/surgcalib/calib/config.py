"""The settings of the calibration pipeline: :class:`CalibConfig`, one section per stage.

Each stage receives its own section (``cfg.init`` to the initialisation, ``cfg.loss`` to the problem,
...). Units: metres, radians, and pixels of the size a field names. Files hold the same nesting, e.g.
``{"method": "surgcalib", "phase1": {"epochs": 2}}``; :func:`load_config` rejects unknown keys and wrong
types naming the file and the dotted field. The evidence for the defaults is in ``docs/decisions/``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from surgcalib.dataclass_io import from_dict, load_mapping, merge, to_dict
from surgcalib.errors import ConfigError

METHODS = ("surgcalib", "pnp-kabsch")
INIT_METHODS = ("auto", "pnp", "kinematic")
OPTIMISERS = ("adam", "lm")
WEIGHTINGS = ("iou", "uniform")
VIEWS = ("auto", "left", "stereo")


def _positive(section: str, obj: Any, names: tuple[str, ...], strict: bool = True) -> None:
    for name in names:
        v = getattr(obj, name)
        if (v <= 0) if strict else (v < 0):
            raise ConfigError(f"{section}.{name} must be {'>' if strict else '>='} 0, got {v}")


@dataclass
class InitConfig:
    """Step 1: the per-frame pose before render-and-compare (``pnp``: per-frame EPnP; ``kinematic``: one
    PnP over every frame through the reported kinematics, then per-frame refinement around that prior)."""

    method: str = "auto"
    """``pnp``, ``kinematic`` or ``auto`` (kinematic for the surgcalib method, pnp for pnp-kabsch)."""
    keypoints: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7)
    """Per-arm keypoint numbers (1..7) the initialisation may use."""
    inlier_mm: float = 1.0
    """A label is an inlier (of RANSAC, of the per-frame refinement, of the global PnP at the least)
    within this many millimetres of its model point at the instrument's depth: ``inlier_mm · f / depth``
    pixels, so the setting holds at any resolution, focal length and instrument distance."""
    mad_k: float = 3.0
    """Relative gates: a frame's reprojection RMS (mm at its depth) is an outlier above the median +
    k · 1.4826 · MAD over the arm's frames, and the global PnP's inlier threshold widens to that of the
    labels' errors, so a model that is not exactly the instrument lowers every frame's fit without
    removing frames wholesale."""
    min_points: int = 4
    """Per-frame PnP: frames with fewer keypoints are skipped."""
    depth_range: tuple[float, float] = (0.02, 0.40)
    """Per-frame PnP: accepted camera depth (m) of the shaft origin (rejects mirror solutions)."""
    prior_trans_mm: float = 5.0
    """Kinematic init: standard deviation (mm) of the prior's position in the per-frame refinement."""
    prior_rot_deg: float = 2.0
    """Kinematic init: standard deviation (deg) of the prior's orientation."""
    rounds: int = 5
    """Kinematic init: at most this many rounds of (hand-eye fit, refinement from its prior)."""
    round_tol_mm: float = 0.1
    """Kinematic init: the rounds stop when T and the insertion correction move less than this (mm)."""
    round_tol_deg: float = 0.05
    """Kinematic init: ... and the rotation less than this (deg)."""
    insertion: bool = True
    """Kinematic init: estimate a constant insertion (q3) correction for the prior."""
    jaw_length: bool = True
    """Kinematic init: measure the instrument's jaw length against the kinematics and use it where the data
    identify it (:mod:`surgcalib.calib.jaw_length`)."""
    shaft_from_mask: bool = True
    """surgcalib method: turn each initial pose about its jaw pivot's viewing ray until its shaft runs along
    the mask's shaft in the image (:mod:`surgcalib.calib.shaft_mask`), before the RCM point is formed."""
    insertion_min_frames: int = 100
    """The insertion correction is estimated only on calibrations of at least this many frames."""
    insertion_prior_mm: float = 10.0
    """Zero-mean prior (mm, standard deviation) on the insertion correction."""

    def resolve(self, method: str) -> str:
        """The initialisation used by calibration ``method`` (``auto`` resolved)."""
        if self.method != "auto":
            return self.method
        return "kinematic" if method == "surgcalib" else "pnp"

    def use_insertion(self, n_frames: int) -> bool:
        """Whether the kinematic init estimates the insertion correction for ``n_frames`` frames."""
        return bool(self.insertion) and int(n_frames) >= self.insertion_min_frames

    def __post_init__(self) -> None:
        if self.method not in INIT_METHODS:
            raise ConfigError(f"init.method must be one of {INIT_METHODS}, got {self.method!r}")
        self.keypoints = tuple(int(v) for v in self.keypoints)
        if not set(self.keypoints) <= set(range(1, 8)) or len(self.keypoints) < 4:
            raise ConfigError(f"init.keypoints must be >= 4 of 1..7, got {list(self.keypoints)}")
        lo, hi = self.depth_range = tuple(float(v) for v in self.depth_range)  # type: ignore[assignment]
        if not 0 < lo < hi:
            raise ConfigError(f"init.depth_range must be 0 < lo < hi, got {list(self.depth_range)}")
        _positive("init", self, ("inlier_mm", "mad_k", "prior_trans_mm", "prior_rot_deg", "round_tol_mm",
                                 "round_tol_deg", "insertion_prior_mm", "min_points", "rounds"))


@dataclass
class RCMConfig:
    """Step 2: the remote centre of motion as the robust intersection of the shaft lines."""

    threshold: float = 0.004
    """Lines farther than this (m) from the current estimate are outliers."""
    max_iters: int = 10
    """Maximum re-solves with outlier rejection."""

    def __post_init__(self) -> None:
        _positive("rcm", self, ("threshold", "max_iters"))


@dataclass
class LossConfig:
    """The render-and-compare objective (both phases): weights and the scales that normalise them."""

    silh: float = 1.0
    """Weight of the silhouette L1 against the arm's mask (other arms' pixels ignored)."""
    px: float = 0.0
    """Weight of the colour L1 inside the mask (needs a model whose appearance was fitted to the images)."""
    kpt: float = 0.5
    """Weight of the keypoint term (pivot and the order-free tips), divided by ``kpt_scale_px``."""
    kpt_scale_px: float = 20.0
    """Pixel scale (render size) that makes the keypoint term O(1)."""
    kpt_huber_px: float = 3.0
    """Keypoint residuals beyond this (px) count linearly."""
    rcm: float = 0.05
    """Weight of the phase-2 RCM term (squared shaft-line distance to the frozen RCM / ``rcm_scale``²)."""
    rcm_scale: float = 0.002
    """Distance (m) that normalises the RCM term."""
    joint: float = 0.05
    """Weight of the prior keeping (α, θ_l, θ_r) near the reported joints, per ``joint_scale``²."""
    joint_scale: float = 0.1
    """Angle (rad) that normalises the joint prior."""

    def __post_init__(self) -> None:
        _positive("loss", self, ("silh", "px", "kpt", "rcm", "joint"), strict=False)
        _positive("loss", self, ("kpt_scale_px", "kpt_huber_px", "rcm_scale", "joint_scale"))


@dataclass
class OptimConfig:
    """The per-frame optimiser of both phases."""

    optimiser: str = "adam"
    """``adam`` (the paper's) or ``lm`` (Levenberg-Marquardt, finite-difference Jacobian)."""
    lr_rot: float = 3e-3
    """Adam step on the shaft rotation increment (rad)."""
    lr_trans: float = 3e-4
    """Adam step on the shaft translation increment (m)."""
    lr_joint: float = 1e-2
    """Adam step on α, θ_l, θ_r (rad)."""
    lm_damping: float = 1e-3
    """Initial LM damping, relative to the diagonal of JᵀJ."""
    lm_fd_step: tuple[float, float, float] = (2e-4, 2e-3, 5e-3)
    """LM finite-difference steps: translation (m), rotation (rad), joints (rad)."""
    batch_size: int = 8
    """Frames rendered together in one call."""

    def __post_init__(self) -> None:
        if self.optimiser not in OPTIMISERS:
            raise ConfigError(f"optim.optimiser must be one of {OPTIMISERS}, got {self.optimiser!r}")
        self.lm_fd_step = tuple(float(v) for v in self.lm_fd_step)  # type: ignore[assignment]
        if len(self.lm_fd_step) != 3:
            raise ConfigError(f"optim.lm_fd_step must have 3 values, got {list(self.lm_fd_step)}")
        _positive("optim", self, ("lr_rot", "lr_trans", "lr_joint"), strict=False)
        _positive("optim", self, ("lm_damping", "batch_size"))


@dataclass
class Phase1Config:
    """Step 3: passes over all frames, p_rcm re-estimated after each."""

    epochs: int = 3
    """Passes over all frames."""
    steps: int = 10
    """Optimiser steps per batch in one pass."""

    def __post_init__(self) -> None:
        _positive("phase1", self, ("epochs", "steps"), strict=False)


@dataclass
class Phase2Config:
    """Step 4: per-frame refinement with p_rcm frozen and the RCM term, each frame stopping on its own."""

    max_iters: int = 40
    """Upper bound of the iterations."""
    patience: int = 5
    """A frame stops after this many iterations without a relative improvement of ``min_delta``."""
    min_delta: float = 1e-4
    """Relative loss decrease that counts as an improvement."""

    def __post_init__(self) -> None:
        _positive("phase2", self, ("max_iters",), strict=False)
        _positive("phase2", self, ("patience", "min_delta"))


@dataclass
class HandEyeConfig:
    """Step 5: the weighted Kabsch-Umeyama fit of T_cam_base and which frames enter it."""

    mad_k: float = 3.0
    """A frame is an outlier when its residual exceeds median + k · 1.4826 · MAD (iterated)."""
    iou_mad_k: float = 3.0
    """A frame is excluded when its final mask IoU is below the arm's median IoU - k · 1.4826 · MAD."""
    weighting: str = "iou"
    """Weights of the fit: ``iou`` (each frame's final mask IoU) or ``uniform``."""
    frame_axes: bool = True
    """Fit the rotation to the frames' shaft-frame axes too, each axis weighted by its own residual scale,
    where the points alone are not well posed (:meth:`~surgcalib.calib.handeye.HandEyeFit.well_posed`): the
    axes fix what a clip whose pivots barely move leaves free, and elsewhere would bias the rotation with
    the roll joint's errors (decision 0011)."""
    select: bool = True
    """Compare the method's estimate with simpler ones on held-out frames and return the better
    (:mod:`surgcalib.calib.select`)."""
    select_folds: int = 5
    """Cross-validation folds (contiguous blocks of frames) of that comparison."""
    select_z: float = 2.0
    """Another estimate is returned only when it is better at the one-sided level this many normal standard
    errors give (2: 97.7 %), tested with Student's t over the folds (its standard error is the folds')."""

    def __post_init__(self) -> None:
        if self.weighting not in WEIGHTINGS:
            raise ConfigError(f"handeye.weighting must be one of {WEIGHTINGS}, got {self.weighting!r}")
        _positive("handeye", self, ("mad_k", "iou_mad_k", "select_z"))
        if self.select_folds < 2:
            raise ConfigError(f"handeye.select_folds must be >= 2, got {self.select_folds}")


@dataclass
class UncertaintyConfig:
    """The uncertainty of T_cam_base: a moving-block bootstrap of the hand-eye fit plus the spread of its fits on
    disjoint segments and an error shared by every frame (:mod:`surgcalib.calib.uncertainty`)."""

    n_boot: int = 200
    """Bootstrap replicates (0: no uncertainty)."""
    block: int = 5
    """Contiguous frames per resampled block (neighbouring frames share their errors; chosen on twin seeds,
    benchmarks/results/uncertainty/)."""
    seed: int = 0
    """Seed of the resampling."""
    segments: int = 3
    """Disjoint contiguous parts of the recording fitted on their own: their spread is the systematic term
    that resampling frames cannot see."""
    scale: float = 0.0
    """Factor on the segments' spread added to the bootstrap's (0: none); calibrated on twin seeds,
    docs/decisions/0013-uncertainty-shared-error.md."""
    inflation: float = 1.5
    """Factor on the bootstrap's replicates (1: as resampled); calibrated on twin seeds as ``scale``."""
    shared_offset_mm: float = 1.0
    """Size (mm per axis) of the shift of the workspace centroid that every frame shares (a depth bias of the
    instrument model, the kinematic error over this workspace), which neither resampling nor segments see;
    calibrated on twin seeds as ``scale``."""
    shared_warp_mm: float = 0.1
    """Size (mm per axis at the pivots) of the shared non-rigid error that turns the fit through the
    workspace's levers (0: none); calibrated on twin seeds as ``scale``."""
    shared_axis_deg: float = 3.0
    """The same shared error's size (deg) on the frame axes, where the hand-eye fit used them (0: the axes
    are not credited, the pivots alone bound the rotation)."""

    def __post_init__(self) -> None:
        _positive("uncertainty", self, ("n_boot", "seed", "scale", "shared_offset_mm", "shared_warp_mm",
                                       "shared_axis_deg"),
                  strict=False)
        _positive("uncertainty", self, ("block", "segments", "inflation"))


@dataclass
class ModelConfig:
    """The procedural Gaussian model of the instrument that is rendered."""

    n_gaussians: int = 3000
    """Gaussians over the four parts."""
    size_factor: float = 0.5
    """Gaussian extent relative to the builder's default (1.0 renders a silhouette ~1.2x too large)."""

    def __post_init__(self) -> None:
        _positive("model", self, ("n_gaussians", "size_factor"))


@dataclass
class StereoConfig:
    """The right view in the render-and-compare refinement (``views: stereo``; :mod:`surgcalib.calib.stereo`)."""

    weight: float = 1.0
    """Weight of the right view's silhouette and keypoint terms relative to the left view's."""
    depth: float = 1.0
    """Weight of L_depth: the model's pivot and tips along the left camera's ray against the ones
    triangulated from both views' keypoints (the left image alone sees depth only through the apparent
    size, which a model slightly larger or smaller than the instrument biases)."""
    depth_scale_mm: float = 2.0
    """Distance along the ray (mm) that normalises L_depth and where its Huber turns linear."""
    phase1: bool = False
    """Render the right view in phase 1 too (else only in phase 2 and the read-out; the right keypoint term
    and L_depth, which render nothing, are in both phases). Off by default: phase 2 fixes the depth with
    the same accuracy, and the right render is half of a stereo run's cost."""
    render_scale: float = 1.0
    """The right silhouette is rendered and compared at this fraction of ``render_size`` (its keypoints stay
    at ``render_size``); the right view's image work costs about its square."""
    init: bool = True
    """The kinematic initialisation uses the right keypoints too (:mod:`surgcalib.calib.stereo_init`):
    its global PnP and per-frame refinements then see depth through the disparity, not the model's size."""

    def __post_init__(self) -> None:
        _positive("stereo", self, ("weight", "depth"), strict=False)
        _positive("stereo", self, ("depth_scale_mm", "render_scale"))
        if self.render_scale > 1:
            raise ConfigError(f"stereo.render_scale must be in (0, 1], got {self.render_scale}")


@dataclass
class CalibConfig:
    """Settings of :func:`surgcalib.calib.calibrate` (SurgCalib, paper Sec. III and Algorithm 1)."""

    method: str = "surgcalib"
    """``surgcalib`` (init, RCM, phase 1, phase 2, hand-eye) or ``pnp-kabsch`` (keypoint-only baseline)."""
    render_size: tuple[int, int] = (320, 256)
    """(W, H) at which the model is rendered and compared with the masks and keypoints."""
    seed: int = 0
    """Seed of every random choice (RANSAC, model construction)."""
    threads: int = 2
    """torch CPU threads."""
    views: str = "auto"
    """``left`` (the left image only), ``stereo`` (each frame's pose refined against both images through the
    stereo extrinsics) or ``auto`` (stereo when the recording has right frames and right masks or keypoints)."""
    init: InitConfig = field(default_factory=InitConfig)
    rcm: RCMConfig = field(default_factory=RCMConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    phase1: Phase1Config = field(default_factory=Phase1Config)
    phase2: Phase2Config = field(default_factory=Phase2Config)
    handeye: HandEyeConfig = field(default_factory=HandEyeConfig)
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)

    @property
    def init_method(self) -> str:
        """The initialisation actually used (``init.method`` with ``auto`` resolved)."""
        return self.init.resolve(self.method)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.views not in VIEWS:
            raise ConfigError(f"views must be one of {VIEWS}, got {self.views!r}")
        self.render_size = tuple(int(v) for v in self.render_size)  # type: ignore[assignment]
        if len(self.render_size) != 2 or min(self.render_size) < 16:
            raise ConfigError(f"render_size must be (W, H) >= 16 px, got {list(self.render_size)}")
        _positive("config", self, ("threads",))

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (nested sections as mappings, tuples as lists)."""
        return to_dict(self)

    def updated(self, changes: dict[str, Any], source: str = "overrides") -> CalibConfig:
        """A copy with the nested mapping ``changes`` applied (validated; errors name ``source``)."""
        return config_from_dict(merge(self.to_dict(), changes), source)

    def replace(self, **changes: Any) -> CalibConfig:
        """A copy with top-level fields replaced (validated)."""
        return dataclasses.replace(self, **changes)


INIT_RENAMED = {
    "reproj_px": "init.inlier_mm (the inlier threshold in mm at the instrument's depth; 1 mm is about 8 px on "
                 "the 640x512 twin)",
    "max_rms_px": "init.mad_k (a frame's RMS is rejected only as an outlier among the frames: median + k MAD)",
}
"""Fields of :class:`InitConfig` that were replaced by scale-free ones: old name -> the field to use."""


def config_from_dict(data: dict[str, Any], source: str = "config") -> CalibConfig:
    """A :class:`CalibConfig` from a nested mapping; unknown keys and wrong types name ``source``, and a
    replaced field (:data:`INIT_RENAMED`) names the one to use."""
    init = data.get("init") if isinstance(data, dict) else None
    replaced = sorted(set(init) & set(INIT_RENAMED)) if isinstance(init, dict) else []
    if replaced:
        raise ConfigError(f"{source}: init.{replaced[0]} is no longer a setting (pixel gates do not carry over "
                          f"between recordings); use {INIT_RENAMED[replaced[0]]}")
    return from_dict(CalibConfig, data, source)


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> CalibConfig:
    """Read a JSON or YAML config file and apply the nested ``overrides`` (e.g. the CLI flags a user set)."""
    data = load_mapping(path)
    return config_from_dict(merge(data, overrides or {}), source=str(path))
