"""A family of twin worlds: what a recording may differ in from the model the calibration assumes.

A :class:`World` is one small dataclass per variation axis (``docs/twin.md`` lists axes, levels and
ranges); each default is the twin's own world, so ``World()`` writes exactly what the twin writes without
one. :func:`sample_world` draws a world for a level (``none``, ``low``, ``realistic``, ``severe``) on some
or all axes; every axis draws from its own stream, so an axis draws the same values whether it is varied
alone or with the others. The kinematic model the method uses (``PSM.classic_lnd()``) is never varied:
the world's instrument, camera and labeller differ from it, and that mismatch is what a world tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from surgcalib.data.synth.camera import StereoRig
from surgcalib.data.synth.errors import LEVELS as ERROR_LEVELS
from surgcalib.data.synth.errors import ErrorModel
from surgcalib.data.synth.labels import LabelStyle
from surgcalib.data.synth.lnd import DEFAULT_GEOMETRY, LNDGeometry
from surgcalib.data.synth.scene import MATERIALS, Imperfections, Material
from surgcalib.data.synth.tissue import Tissue
from surgcalib.dataclass_io import from_dict, load_mapping, to_dict
from surgcalib.errors import SurgcalibError

#: Variation levels, from the twin's own world to the strongest variation.
VARY_LEVELS = ("none", "low", "realistic", "severe")
#: Variation axes (``--vary-axes`` names; the fields of :class:`World`).
AXES = ("geometry", "conventions", "appearance", "camera", "motion", "kinematics", "labels", "lag")
#: Share of the severe range drawn at each level.
_SPAN = {"low": 0.25, "realistic": 0.5, "severe": 1.0}
DOT_CONVENTIONS = ("fixed", "facing")
PAIR_SWAPS = ("none", "video", "frame")


@dataclass(frozen=True)
class ConventionsAxis:
    """How a labeller names the two dots of each pair (ids 1/7 on the shaft, 2/6 on the wrist; +7 PSM3).

    Attributes:
        dots: "fixed" (the azimuths of ``docs/conventions.md``) or "facing" (per camera and frame, the
            lower id goes to the dot of the pair nearer that camera).
        pair_swap: "none", "video" (the ids of both pairs swapped in a whole video, both cameras) or
            "frame" (swapped on single frames, per camera).
        swap_rate: share of videos (or frames) with the ids swapped.
    """

    dots: str = "fixed"
    pair_swap: str = "none"
    swap_rate: float = 0.0

    def __post_init__(self) -> None:
        if self.dots not in DOT_CONVENTIONS:
            raise ValueError(f"dots must be one of {DOT_CONVENTIONS}, got {self.dots!r}")
        if self.pair_swap not in PAIR_SWAPS:
            raise ValueError(f"pair_swap must be one of {PAIR_SWAPS}, got {self.pair_swap!r}")
        if not 0.0 <= self.swap_rate <= 1.0:
            raise ValueError(f"swap_rate must be within 0..1, got {self.swap_rate}")


@dataclass(frozen=True)
class AppearanceAxis:
    """How the scene looks (factors of the twin's defaults; 1 = unchanged).

    Attributes:
        instrument_tint: per channel (linear RGB) factor of the instrument's albedo.
        specular: factor of the instrument's specular strength.
        tissue_contrast: factor of the tissue albedo's deviation from its mean (texture contrast).
        tissue_tint: per channel factor of the tissue's albedo.
        falloff: exponent of the light's fall-off with distance (2 = inverse square).
        blur: factor of the optical blur (in-focus and defocus sigmas).
        noise: factor of the sensor noise's standard deviation.
        jpeg_quality: 1..100 passes each frame through JPEG at that quality; 0 does not.
    """

    instrument_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    specular: float = 1.0
    tissue_contrast: float = 1.0
    tissue_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    falloff: float = 2.0
    blur: float = 1.0
    noise: float = 1.0
    jpeg_quality: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be within 0..100, got {self.jpeg_quality}")


@dataclass(frozen=True)
class CameraAxis:
    """The endoscope's intrinsics relative to the SurgPose-like rig (both cameras alike).

    Attributes:
        focal_scale: factor of fx, fy.
        principal_shift: ``(dx, dy)`` shift of the principal point as a share of ``(W, H)``.
        distortion_scale: factor of the radial coefficients (k1, k2, k3).
        tangential: added to ``(p1, p2)``.
    """

    focal_scale: float = 1.0
    principal_shift: tuple[float, float] = (0.0, 0.0)
    distortion_scale: float = 1.0
    tangential: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not 0.3 <= self.focal_scale <= 3.0:
            raise ValueError(f"focal_scale must be within 0.3..3, got {self.focal_scale}")


@dataclass(frozen=True)
class MotionAxis:
    """How much and how fast the instruments move (factors of the twin's trajectories).

    Attributes:
        amplitude: factor of the wrist point's excursion about its mean over the video.
        articulation: factor of the roll, wrist pitch and yaw excursions about their means.
        speed: factor of the playback speed (2 = the same kind of motion twice as fast).
    """

    amplitude: float = 1.0
    articulation: float = 1.0
    speed: float = 1.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.amplitude <= 1.0 and 0.0 <= self.articulation <= 1.0 and 0.1 <= self.speed <= 10.0):
            raise ValueError(f"amplitude and articulation must be within 0..1 and speed within 0.1..10, got {self}")


@dataclass(frozen=True)
class KinematicsAxis:
    """The kinematic error beyond the ``noise`` argument.

    Attributes:
        level: error level (``errors.LEVELS``) replacing ``noise``; None keeps ``noise``.
        insertion_bias: added to the insertion (q3) offset of every arm (m).
        hysteresis: factor of the backlash widths.
    """

    level: str | None = None
    insertion_bias: float = 0.0
    hysteresis: float = 1.0

    def __post_init__(self) -> None:
        if self.level is not None and self.level not in ERROR_LEVELS:
            raise ValueError(f"level must be one of {ERROR_LEVELS} or null, got {self.level!r}")
        if self.hysteresis < 0.0:
            raise ValueError(f"hysteresis must be >= 0, got {self.hysteresis}")


@dataclass(frozen=True)
class LagAxis:
    """Video/kinematics lag used when ``write_twin`` is given none (image frame n pairs with sample n + frames)."""

    frames: int = 0


@dataclass(frozen=True)
class World:
    """One world of the twin: one entry per axis of :data:`AXES` (defaults: the twin's own world)."""

    geometry: LNDGeometry = field(default=DEFAULT_GEOMETRY)
    conventions: ConventionsAxis = field(default_factory=ConventionsAxis)
    appearance: AppearanceAxis = field(default_factory=AppearanceAxis)
    camera: CameraAxis = field(default_factory=CameraAxis)
    motion: MotionAxis = field(default_factory=MotionAxis)
    kinematics: KinematicsAxis = field(default_factory=KinematicsAxis)
    labels: LabelStyle = field(default_factory=LabelStyle)
    lag: LagAxis = field(default_factory=LagAxis)

    def to_dict(self) -> dict:
        return to_dict(self)


def world_from_dict(data: dict, source: str = "world") -> World:
    """A :class:`World` from a (partial) mapping; unknown keys and bad values are a ConfigError naming
    ``source`` and the key."""
    return from_dict(World, data, source)


def load_world(path: str | Path) -> World:
    """A :class:`World` from a YAML or JSON file holding the World as a mapping (axes left out: default)."""
    return world_from_dict(load_mapping(path), str(path))


def parse_axes(axes: str | Sequence[str]) -> tuple[str, ...]:
    """``"all"``, a comma-separated string or a sequence of axis names -> a tuple of :data:`AXES`."""
    if isinstance(axes, str):
        axes = AXES if axes.strip() == "all" else [a.strip() for a in axes.split(",") if a.strip()]
    bad = [a for a in axes if a not in AXES]
    if bad or not axes:
        raise SurgcalibError(f"variation axes must be 'all' or a non-empty subset of {', '.join(AXES)}, got {list(axes)}")
    return tuple(a for a in AXES if a in axes)


def _sym(rng: np.random.Generator, half: float, n: int | None = None):
    """Uniform on ``[-half, half]``."""
    return rng.uniform(-half, half, n)


def _factor(rng: np.random.Generator, most: float, span: float, n: int | None = None):
    """Log-uniform factor within ``[1 / most**span, most**span]``."""
    return np.exp(rng.uniform(-1.0, 1.0, n) * np.log(most) * span)


def _geometry(rng: np.random.Generator, level: str) -> LNDGeometry:
    """Every radius and length within +-20 % x span, the dots +-2 mm x span along their axes."""
    s = _SPAN[level]
    g = DEFAULT_GEOMETRY
    scalar = ("shaft_radius", "clevis_radius", "clevis_length", "clevis_pin_radius", "wrist_radius",
              "wrist_half_width", "wrist_half_height", "wrist_length", "yaw_prong_radius", "jaw_length", "jaw_width")
    vals = {k: float(getattr(g, k) * (1.0 + _sym(rng, 0.2 * s))) for k in scalar}
    dz, dx = _sym(rng, 0.002 * s, 2), _sym(rng, 0.002 * s, 2)
    vals["shaft_dot_z"] = tuple(float(z + d) for z, d in zip(g.shaft_dot_z, dz))
    vals["wrist_dot_x"] = tuple(float(x + d) for x, d in zip(g.wrist_dot_x, dx))
    return LNDGeometry(**vals)


def _conventions(rng: np.random.Generator, level: str) -> ConventionsAxis:
    """low: the facing dot gets the lower id; realistic: fixed or facing, and whole videos swapped with
    probability 0.5; severe: facing, and single frames swapped."""
    if level == "low":
        return ConventionsAxis("facing")
    if level == "severe":
        return ConventionsAxis("facing", "frame", float(rng.uniform(0.1, 0.4)))
    return ConventionsAxis(str(rng.choice(DOT_CONVENTIONS)), "video", 0.5)


def _appearance(rng: np.random.Generator, level: str) -> AppearanceAxis:
    s = _SPAN[level]
    jpeg = {"low": (85, 98), "realistic": (55, 95), "severe": (25, 80)}[level]
    return AppearanceAxis(
        instrument_tint=tuple(float(x) for x in _factor(rng, 1.6, s) * _factor(rng, 1.25, s, 3)),
        specular=float(_factor(rng, 3.0, s)),
        tissue_contrast=float(_factor(rng, 2.0, s)),
        tissue_tint=tuple(float(x) for x in _factor(rng, 1.3, s, 3)),
        falloff=float(2.0 + _sym(rng, 0.8 * s)),
        blur=float(_factor(rng, 2.5, s)),
        noise=float(_factor(rng, 3.0, s)),
        jpeg_quality=int(rng.integers(jpeg[0], jpeg[1] + 1)),
    )


def _camera(rng: np.random.Generator, level: str) -> CameraAxis:
    s = _SPAN[level]
    return CameraAxis(focal_scale=float(1.0 + _sym(rng, 0.2 * s)),
                      principal_shift=tuple(float(x) for x in _sym(rng, 0.06 * s, 2)),
                      distortion_scale=float(1.0 + _sym(rng, 0.6 * s)),
                      tangential=tuple(float(x) for x in _sym(rng, 1e-3 * s, 2)))


#: Per level: (amplitude, articulation) of a still world and the speed of a fast one.
_MOTION = {"low": (0.5, 0.6, 1.5), "realistic": (0.15, 0.25, 2.0), "severe": (0.05, 0.08, 3.0)}


def _motion(rng: np.random.Generator, level: str) -> MotionAxis:
    """Either a still world (little motion: the tool tips span ~2 mm along their thinnest axis at
    severe over 200 frames, ~4 mm at realistic) or a fast one."""
    amp, art, speed = _MOTION[level]
    jitter = float(_factor(rng, 1.3, 1.0))
    if rng.uniform() < 0.5:
        return MotionAxis(amplitude=min(amp * jitter, 1.0), articulation=min(art * jitter, 1.0))
    return MotionAxis(speed=speed * jitter)


def _kinematics(rng: np.random.Generator, level: str) -> KinematicsAxis:
    s = _SPAN[level]
    return KinematicsAxis(level=level, insertion_bias=float(_sym(rng, 0.008 * s)),
                          hysteresis=float(1.0 + rng.uniform(0.0, 2.0 * s)))


def _labels(rng: np.random.Generator, level: str) -> LabelStyle:
    sigma = {"low": (0.5, 1.0), "realistic": (0.7, 2.0), "severe": (1.5, 4.0)}[level]
    swap = {"low": (0.02, 0.05), "realistic": (0.03, 0.12), "severe": (0.1, 0.25)}[level]
    return LabelStyle(sigma_px=float(rng.uniform(*sigma)), swap_rate=float(rng.uniform(*swap)),
                      extra_rate=float(rng.uniform(0.02, 0.5 * _SPAN[level])))


def _lag(rng: np.random.Generator, level: str) -> LagAxis:
    """A non-zero lag of up to 2, 4 or 8 frames either way."""
    most = {"low": 2, "realistic": 4, "severe": 8}[level]
    return LagAxis(int(rng.choice([-1, 1]) * rng.integers(1, most + 1)))


_DRAW = {"geometry": _geometry, "conventions": _conventions, "appearance": _appearance, "camera": _camera,
         "motion": _motion, "kinematics": _kinematics, "labels": _labels, "lag": _lag}


def sample_world(level: str, axes: str | Sequence[str], rng: np.random.Generator) -> World:
    """Draw a world: the axes ``axes`` ("all" or names of :data:`AXES`) varied at ``level``, the others
    at their defaults. Each axis draws from its own stream spawned from ``rng`` (always all of them), so
    an axis gets the same values alone as together with others. ``level="none"`` is ``World()``."""
    if level not in VARY_LEVELS:
        raise SurgcalibError(f"vary level must be one of {', '.join(VARY_LEVELS)}, got {level!r}")
    chosen = parse_axes(axes)
    streams = dict(zip(AXES, rng.spawn(len(AXES))))
    if level == "none":
        return World()
    return World(**{a: _DRAW[a](streams[a], level) for a in chosen})


def apply_kinematics(model: ErrorModel, axis: KinematicsAxis) -> ErrorModel:
    """``model`` with the axis's extra insertion bias and hysteresis (unchanged at the defaults)."""
    if axis.insertion_bias != 0.0:
        offset = model.offset.copy()
        offset[2] += axis.insertion_bias
        model = replace(model, offset=offset)
    if axis.hysteresis != 1.0:
        model = replace(model, backlash=model.backlash * axis.hysteresis)
    return model



def apply_camera(rig: StereoRig, axis: CameraAxis) -> StereoRig:
    """``rig`` with the axis's focal length, principal point and distortion (unchanged at the defaults)."""
    if axis == CameraAxis():
        return rig
    W, H = rig.size
    cams = []
    for K, dist in ((rig.K_left, rig.dist_left), (rig.K_right, rig.dist_right)):
        K, dist = K.copy(), dist.copy()
        K[0, 0] *= axis.focal_scale
        K[1, 1] *= axis.focal_scale
        K[0, 2] += axis.principal_shift[0] * W
        K[1, 2] += axis.principal_shift[1] * H
        dist[[0, 1, 4]] *= axis.distortion_scale
        dist[2:4] += axis.tangential
        cams.append((K, dist))
    return replace(rig, K_left=cams[0][0], dist_left=cams[0][1], K_right=cams[1][0], dist_right=cams[1][1])


def apply_tissue(tissue: Tissue, axis: AppearanceAxis) -> Tissue:
    """``tissue`` with the axis's texture contrast and colour (unchanged at the defaults)."""
    if axis.tissue_contrast == 1.0 and axis.tissue_tint == (1.0, 1.0, 1.0):
        return tissue
    mean = tissue.albedo.reshape(-1, 3).mean(0)
    alb = (mean + axis.tissue_contrast * (tissue.albedo - mean)) * np.asarray(axis.tissue_tint, np.float32)
    return replace(tissue, albedo=np.ascontiguousarray(np.clip(alb, 0.0, 1.0), dtype=np.float32))


def materials(axis: AppearanceAxis) -> tuple[Material, ...]:
    """The instrument's materials tinted and with their specular strength scaled."""
    if axis.instrument_tint == (1.0, 1.0, 1.0) and axis.specular == 1.0:
        return MATERIALS
    tint = np.asarray(axis.instrument_tint)
    return tuple(replace(m, albedo=tuple(float(x) for x in np.clip(np.asarray(m.albedo) * tint, 0.0, 1.0)),
                         specular=m.specular * axis.specular) for m in MATERIALS)


def imperfections(axis: AppearanceAxis, base: Imperfections = Imperfections()) -> Imperfections:
    """``base`` with the axis's blur, sensor noise and compression (unchanged at the defaults)."""
    if axis.blur == 1.0 and axis.noise == 1.0 and axis.jpeg_quality == 0:
        return base
    return replace(base, sharp_px=base.sharp_px * axis.blur, defocus_px=base.defocus_px * axis.blur,
                   read_noise=base.read_noise * axis.noise, shot_noise=base.shot_noise * axis.noise**2,
                   jpeg_quality=axis.jpeg_quality)
