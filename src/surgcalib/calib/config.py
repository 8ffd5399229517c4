"""The one configuration object of the calibration pipeline (:class:`CalibConfig`).

Every number the method needs and the paper does not give lives here, with a docstring saying what it
does and why it has its value (the evidence is in ``docs/calibration.md``). A config is loaded from a
JSON or YAML file with :func:`load_config`; unknown keys and wrong types are errors, not warnings.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import yaml

from surgcalib.errors import ConfigError

METHODS = ("surgcalib", "pnp-kabsch")
OPTIMISERS = ("adam", "lm")


@dataclass
class CalibConfig:
    """Settings of :func:`surgcalib.calib.calibrate` (SurgCalib, paper Sec. III and Algorithm 1).

    Units: metres, radians and pixels of the *optimisation* image size unless a field says otherwise.
    """

    method: str = "surgcalib"
    """``"surgcalib"`` (PnP init, RCM, phase 1, phase 2, Kabsch) or ``"pnp-kabsch"`` (the keypoint-only
    baseline: EPnP poses straight into Kabsch-Umeyama, no rendering, no RCM)."""

    render_size: tuple[int, int] = (320, 256)
    """(W, H) at which the model is rendered and compared with the masks/images during the optimisation.
    Half of 640x512: four times fewer pixels, and the silhouette edge still spans ~2 px per mm at the
    working depths. Keypoints are compared at the same scale."""

    # --- step 1: PnP initialisation ---
    init: str = "auto"
    """``"pnp"``: per-frame EPnP + RANSAC (the paper's); ``"kinematic"``: one PnP over all frames with
    the reported kinematics, then the per-frame kinematic prior refined on the frame's keypoints
    (:mod:`surgcalib.calib.kinematic_init`; every frame with valid kinematics gets a pose);
    ``"auto"``: kinematic for ``surgcalib``, pnp for ``pnp-kabsch`` (which stays the per-frame keypoint
    baseline). On the demo twin the kinematic init took PSM3 from 36.9 to 3.2 mm (per-frame EPnP had
    20-37 mm blunders at < 1 px RMS) and PSM1 from 9.2 to 12.6 mm (docs/calibration.md)."""

    @property
    def init_method(self) -> str:
        """The initialisation actually used (``init`` with ``"auto"`` resolved)."""
        if self.init != "auto":
            return self.init
        return "kinematic" if self.method == "surgcalib" else "pnp"

    init_prior_trans_mm: float = 5.0
    """Kinematic init: standard deviation (mm) of the kinematic prior's position in the per-frame
    refinement on the keypoints (``prior_trans_mm`` of :func:`~surgcalib.calib.kinematic_init.init_from_global`).
    The prior carries the reported kinematics' non-rigid error (insertion offset, sag, compliance);
    the keypoints of one frame observe depth weakly. On 16 held-out twin arm-seeds
    (``benchmarks/results/init_compare_grid.md``) 5 mm gave the smallest T_cam_base error and depth
    spread of {5, 10, 20} mm, with and without ``init_insertion`` (20 mm looked best on the 3 seeds it
    was first tried on, and was worst on the 16)."""

    init_prior_rot_deg: float = 2.0
    """Kinematic init: standard deviation (deg) of the prior's orientation (the roll about the shaft
    is poorly observed by 3-5 nearly collinear keypoints; 5° gave a larger depth bias on the twin)."""

    init_insertion: bool = True
    """Kinematic init: estimate a constant correction of the reported insertion q3 together with
    each round's hand-eye fit and build the prior from the corrected kinematics
    (:func:`~surgcalib.calib.kinematic_init.fit_hand_eye_insertion`). A constant q3 error (often
    5-10 mm uncalibrated, ``../shared/docs/dvrk-kinematics.md``) is a spherical warp no rigid
    transform absorbs. On 16 held-out twin arm-seeds with the 5 mm prior: T_cam_base translation
    error 0.95 -> 0.88 mm (mean), mean |depth bias| of the poses 0.80 -> 0.66 mm, depth spread
    1.33 -> 1.18 mm (``init_compare_grid.md``); in the full pipeline on the 6 held-out arm-seeds of
    the protocol (``calib_insertion.md`` vs ``calib.md``) T translation 0.90 vs 1.13 mm (mean of the
    arm means), but rotation 0.71° vs 0.62° and the 3D tip error 4.67 / 3.64 vs 4.55 / 3.56 mm
    (PSM1 / PSM3) slightly worse, within the seed-to-seed spread. With 200 calibration frames (the
    1000-frame / every-5th setting, ``calib_200frames.md``, same 6 held-out arm-seeds): T error
    PSM1 0.66° / 1.75 mm -> 0.43° / 0.52 mm, PSM3 0.48° / 1.49 mm -> 0.43° / 1.09 mm, 3D tip error vs
    the true tips 2.69 -> 2.37 and 2.15 -> 2.05 mm (translation better on 5/6 arm-seeds, rotation on
    6/6). **On by default** for calibrations of at least ``init_insertion_min_frames`` frames (a
    real recording has hundreds); it falls back to 0 with few inliers or at its bound.
    Only the init's prior uses it: the final T_cam_base is the rigid fit of the *reported*
    kinematics, which is what a user applies."""

    init_insertion_min_frames: int = 100
    """``init_insertion`` applies only when at least this many frames are calibrated. With 50 frames of a
    25-s clip it traded rotation for translation (protocol, ``calib_insertion.md`` vs ``calib.md``:
    translation better, rotation and tip error slightly worse; the demo twin, seed 0: t 3.45 -> 2.43 mm
    and 0.63 -> 0.47 mm, R 0.27 -> 0.58° and 1.22 -> 2.14°); with 200 frames it was better on all
    three (``calib_200frames_insertion.md``). Between the two the threshold is not measured."""

    def use_insertion(self, n_frames: int) -> bool:
        """Whether the kinematic init estimates the insertion correction for ``n_frames`` frames."""
        return bool(self.init_insertion) and int(n_frames) >= self.init_insertion_min_frames

    insertion_prior_mm: float = 10.0
    """Zero-mean prior (mm, standard deviation) on that insertion correction: keeps it near 0 when
    the shaft directions barely change over the video (then it cannot be told from a translation)."""

    pnp_keypoints: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7)
    """Per-arm keypoint numbers (1..7, PSM3's ids are these + 7) used by the EPnP initialisation where
    they are labelled/detected. Tips 4/5 are tried in both orders (labels swap)."""

    pnp_reproj_px: float = 8.0
    """RANSAC inlier threshold of ``cv2.solvePnPRansac`` (px at the recording's working size)."""

    pnp_max_rms_px: float = 6.0
    """A frame whose refined PnP reprojection RMS (over its inliers) exceeds this is a PnP failure."""

    pnp_min_points: int = 4
    """Frames with fewer labelled keypoints than this are skipped (EPnP needs 4)."""

    pnp_depth_range: tuple[float, float] = (0.02, 0.40)
    """Accepted camera depth (m) of the shaft origin; PnP solutions outside are failures (mirror
    solutions of near-planar point sets land behind the camera or far away)."""

    # --- step 2: RCM ---
    rcm_threshold: float = 0.004
    """Lines farther than this (m) from the current RCM estimate are outliers in the iterative
    least-squares intersection. The true RCM is a point; 4 mm is ~3x the spread of good PnP lines."""

    rcm_max_iters: int = 10
    """Maximum re-solves of the RCM intersection with outlier rejection."""

    # --- losses (shared by both phases) ---
    lambda_silh: float = 1.0
    """Weight of L_silh: mean L1 between rendered alpha and the arm's mask (pixels of the other arm are
    ignored: the rendered arm is alone, the other may occlude it)."""

    lambda_px: float = 0.0
    """Weight of L_px: mean L1 between the rendered colour and the image inside the arm's mask. 0 by
    default: the procedural model's colours are not fitted to the recording, and a wrong appearance
    biases the pose; set > 0 only with a model whose appearance was fitted to these images."""

    lambda_kpt: float = 0.5
    """Weight of L_kpt: order-free (Chamfer) distance between projected model keypoints and 2D labels,
    divided by ``kpt_scale_px`` so that it is O(1) like the silhouette term."""

    kpt_scale_px: float = 20.0
    """Pixel scale (optimisation size) that normalises the keypoint term; the Huber corner of it is
    ``kpt_huber_px``."""

    kpt_huber_px: float = 3.0
    """Keypoint residuals beyond this many pixels count linearly (robust to a mislabelled point)."""

    lambda_rcm: float = 0.05
    """Weight of L_rcm (phase 2): squared orthogonal distance of the shaft line to the frozen RCM,
    divided by ``rcm_scale`` squared. Kept weak: with the short, nearly parallel bundles of a real
    trajectory the RCM is poorly located along the bundle, and a strong pull (λ_r = 0.5-2 was tried)
    moved the jaw pivots away from the truth on twin data (docs/calibration.md)."""

    rcm_scale: float = 0.002
    """Distance (m) that normalises L_rcm: a line 2 mm from the RCM costs ``lambda_rcm``."""

    lambda_joint: float = 0.05
    """Weak prior keeping (α, θ_l, θ_r) near the reported joints, per rad², scaled by
    ``joint_scale``: the silhouette alone cannot tell a small jaw rotation from a pose change."""

    joint_scale: float = 0.1
    """Angle (rad) that normalises the joint prior."""

    # --- optimiser ---
    optimiser: str = "adam"
    """``"adam"`` (the paper's) or ``"lm"`` (Levenberg-Marquardt on the residuals, finite-difference
    Jacobian from extra renders). See docs/calibration.md for the measurements behind the choice."""

    lr_rot: float = 3e-3
    """Adam step on the shaft rotation increment (rad)."""

    lr_trans: float = 3e-4
    """Adam step on the shaft translation increment (m)."""

    lr_joint: float = 1e-2
    """Adam step on α, θ_l, θ_r (rad)."""

    lm_damping: float = 1e-3
    """Initial Levenberg-Marquardt damping (relative to the diagonal of JᵀJ)."""

    lm_fd_step: tuple[float, float, float] = (2e-4, 2e-3, 5e-3)
    """Finite-difference steps (translation m, rotation rad, joints rad) of the LM Jacobian."""

    # --- phase 1 ---
    phase1_epochs: int = 3
    """M: passes over all frames, p_rcm re-estimated after each."""

    phase1_steps: int = 10
    """Optimiser steps per batch of frames in one phase-1 epoch."""

    batch_size: int = 8
    """Frames rendered together in one call (both phases)."""

    # --- phase 2 ---
    phase2_max_iters: int = 40
    """Upper bound of the per-frame phase-2 iterations."""

    phase2_patience: int = 5
    """K: a frame stops after this many iterations without lowering its loss by ``phase2_min_delta``."""

    phase2_min_delta: float = 1e-4
    """Relative loss decrease that counts as an improvement in phase 2."""

    # --- step 5: hand-eye ---
    kabsch_mad_k: float = 3.0
    """A frame is an outlier of the hand-eye fit when its residual exceeds median + k · 1.4826 · MAD
    (iterated to convergence); also when its final silhouette IoU is below ``min_iou``."""

    min_iou: float = 0.7
    """Frames whose refined silhouette overlaps the mask less than this (IoU) are excluded. The model
    reaches IoU 0.93 at the true pose; on the demo run 0.7 (vs 0.5) halved PSM3's error on video 1
    (40 -> 22 mm, PnP there had 20-37 mm blunders with < 1 px RMS) and left PSM1 unchanged."""

    kabsch_weighting: str = "iou"
    """Weights w_n of the Kabsch-Umeyama fit: ``"iou"`` (the frame's final mask IoU), ``"uniform"``."""

    # --- model ---
    n_gaussians: int = 3000
    """Gaussians of the procedural instrument model (all four parts together)."""

    model_size_factor: float = 0.5
    """``size_factor`` of :func:`surgcalib.instrument.build.procedural` (Gaussian extent). At the
    builder's default 1.0 the rendered silhouette at the true pose covers ~1.2x the twin's mask area
    (IoU 0.82-0.88), and a too-fat model is pushed away from the camera (depth bias); 0.5 gives an area
    ratio of 0.97-1.03 and IoU 0.93-0.94 at 3000 Gaussians (docs/calibration.md)."""

    # --- running ---
    seed: int = 0
    """Seed of every random choice (RANSAC, model construction)."""

    threads: int = 2
    """torch CPU threads."""

    init_rounds: int = 5
    """Kinematic init: at most this many rounds of (hand-eye fit, per-frame refinement from its prior).
    Five do not converge (the last still moves ``T_cam_ref`` 0.16-0.60 mm at 200 frames), but run to
    convergence alone the rounds were worse on held-out twins (t 0.79 -> 0.92 mm on 32 arm-seeds,
    ``init_compare_rounds_200f.md``): the 3D alternation drifts along the insertion/depth trade-off."""

    init_round_tol_mm: float = 0.1
    """Kinematic init: the rounds stop when ``T_cam_ref`` (at the centroid) and the insertion correction
    change by less than this (mm) and the rotation by less than ``init_round_tol_deg``."""

    init_round_tol_deg: float = 0.05
    """Kinematic init: rotation part of the rounds' stopping rule (deg)."""

    init_bundle: tuple[int, ...] = ()
    """Kinematic init: after the hand-eye rounds, a bundle adjustment of ``T_cam_ref`` and a constant
    correction of these joints (1-based; ``(3,)`` = the insertion) on every label of every frame
    together (:func:`~surgcalib.calib.kinematic_init.bundle_adjust`); the final prior is built from
    its corrected kinematics. Empty: off. Applies with the insertion correction (from
    ``init_insertion_min_frames`` frames). **Off by default**: with ``init_rounds`` 40 /
    ``init_round_tol_mm`` 0.02 it lowered the init-only T translation error on 64 held-out twin
    arm-seeds (0.78 -> 0.63 mm, ``init_compare_rounds_200f.md``, ``init_compare_bundle_200f_confirm.md``)
    but not in the full pipeline (200 frames, seeds 6-8; 50 frames, seeds 3-8 and 60-67: PSM1 better,
    PSM3 worse; docs/calibration.md "The depth bias")."""

    init_bundle_prior: tuple[float, float, float] = (0.035, 0.035, 0.010)
    """Zero-mean prior (standard deviation; rad, rad, m) on the bundle adjustment's q1, q2, q3 corrections."""

    def use_bundle(self, n_frames: int) -> tuple[int, ...]:
        """The joints the kinematic init's bundle adjustment corrects for ``n_frames`` frames."""
        return tuple(self.init_bundle) if self.use_insertion(n_frames) else ()

    def __post_init__(self) -> None:
        self.init_bundle = tuple(int(v) for v in self.init_bundle)
        self.init_bundle_prior = tuple(float(v) for v in self.init_bundle_prior)  # type: ignore[assignment]
        self.render_size = tuple(int(v) for v in self.render_size)  # type: ignore[assignment]
        self.pnp_keypoints = tuple(int(v) for v in self.pnp_keypoints)
        self.pnp_depth_range = tuple(float(v) for v in self.pnp_depth_range)  # type: ignore[assignment]
        self.lm_fd_step = tuple(float(v) for v in self.lm_fd_step)  # type: ignore[assignment]
        self.validate()

    def validate(self, source: str = "CalibConfig") -> None:
        """Raise :class:`ConfigError` naming ``source`` and the field when a value cannot be used."""
        if self.method not in METHODS:
            raise ConfigError(f"{source}: method must be one of {METHODS}, got {self.method!r}")
        if self.init not in ("auto", "pnp", "kinematic"):
            raise ConfigError(f"{source}: init must be 'auto', 'pnp' or 'kinematic', got {self.init!r}")
        if self.optimiser not in OPTIMISERS:
            raise ConfigError(f"{source}: optimiser must be one of {OPTIMISERS}, got {self.optimiser!r}")
        if self.kabsch_weighting not in ("iou", "uniform"):
            raise ConfigError(f"{source}: kabsch_weighting must be 'iou' or 'uniform', "
                              f"got {self.kabsch_weighting!r}")
        if len(self.render_size) != 2 or min(self.render_size) < 16:
            raise ConfigError(f"{source}: render_size must be (W, H) >= 16 px, got {self.render_size}")
        if not set(self.pnp_keypoints) <= set(range(1, 8)) or len(self.pnp_keypoints) < 4:
            raise ConfigError(f"{source}: pnp_keypoints must be >= 4 of 1..7, got {self.pnp_keypoints}")
        if len(self.lm_fd_step) != 3:
            raise ConfigError(f"{source}: lm_fd_step must have 3 values, got {self.lm_fd_step}")
        if not set(self.init_bundle) <= {1, 2, 3} or len(set(self.init_bundle)) != len(self.init_bundle):
            raise ConfigError(f"{source}: init_bundle must be distinct joints of 1, 2, 3, got {self.init_bundle}")
        if len(self.init_bundle_prior) != 3 or min(self.init_bundle_prior) <= 0:
            raise ConfigError(f"{source}: init_bundle_prior must be 3 values > 0, got {self.init_bundle_prior}")
        lo, hi = self.pnp_depth_range
        if not 0 < lo < hi:
            raise ConfigError(f"{source}: pnp_depth_range must be 0 < lo < hi, got {self.pnp_depth_range}")
        for name in ("phase1_epochs", "phase1_steps", "phase2_max_iters"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{source}: {name} must be >= 0, got {getattr(self, name)}")
        for name in ("batch_size", "phase2_patience", "n_gaussians", "threads", "pnp_min_points",
                     "rcm_max_iters", "init_rounds"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{source}: {name} must be >= 1, got {getattr(self, name)}")
        for f in fields(self):
            if f.name.startswith(("lambda_", "lr_")) and getattr(self, f.name) < 0:
                raise ConfigError(f"{source}: {f.name} must be >= 0, got {getattr(self, f.name)}")
        for name in ("init_prior_trans_mm", "init_prior_rot_deg", "insertion_prior_mm", "init_round_tol_mm",
                     "init_round_tol_deg",
                     "kpt_scale_px", "kpt_huber_px", "rcm_scale", "joint_scale", "rcm_threshold", "model_size_factor",
                     "pnp_reproj_px", "pnp_max_rms_px", "kabsch_mad_k"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{source}: {name} must be > 0, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    def replace(self, **changes: Any) -> CalibConfig:
        """A copy with ``changes`` applied (validated)."""
        return dataclasses.replace(self, **changes)


def config_from_dict(data: dict[str, Any], source: str = "config") -> CalibConfig:
    """Build a :class:`CalibConfig` from a mapping, rejecting unknown keys and wrong types."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of CalibConfig fields, got {type(data).__name__}")
    known = {f.name: f for f in fields(CalibConfig)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{source}: unknown CalibConfig field(s) {unknown}; known: {sorted(known)}")
    defaults = CalibConfig()
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        ref = getattr(defaults, key)
        if isinstance(ref, tuple):
            if not isinstance(value, (list, tuple)) or len(value) != len(ref) and key not in ("pnp_keypoints", "init_bundle"):
                raise ConfigError(f"{source}: {key} must be a list like {list(ref)}, got {value!r}")
            value = tuple(value)
        elif isinstance(ref, bool) or isinstance(ref, str):
            if not isinstance(value, type(ref)):
                raise ConfigError(f"{source}: {key} must be {type(ref).__name__}, got {value!r}")
        elif isinstance(ref, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{source}: {key} must be an integer, got {value!r}")
        elif isinstance(ref, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{source}: {key} must be a number, got {value!r}")
            value = float(value)
        kwargs[key] = value
    try:
        cfg = CalibConfig(**{**defaults.to_dict(), **kwargs})
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise ConfigError(str(exc).replace("CalibConfig", source, 1)) from None
        raise ConfigError(f"{source}: {exc}") from None
    return cfg


def load_config(path: str | Path, **overrides: Any) -> CalibConfig:
    """Read a JSON (``.json``) or YAML (anything else) file of CalibConfig fields; apply ``overrides``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    text = path.read_text()
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: not valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'}: "
                          f"{exc}") from None
    if data is None:
        data = {}
    data = {**(data if isinstance(data, dict) else {"<not a mapping>": data}), **overrides}
    if "<not a mapping>" in data:
        raise ConfigError(f"{path}: expected a mapping of CalibConfig fields at the top level")
    return config_from_dict(data, source=str(path))
