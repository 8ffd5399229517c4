"""Analytic Large Needle Driver geometry for the twin: convex solids in the instrument's part frames.

Default dimensions follow ``../shared/docs/dvrk-kinematics.md`` (8 mm shaft, 9.1 mm pitch-to-yaw link,
10.2 mm jaws) and put every keypoint of ``docs/conventions.md`` on a surface: the shaft dots on the shaft
(radius 4 mm), the wrist dots on the wrist link's faces (|y5| = 2.8 mm), the pivot dot on the yaw-pin end,
the tips at the jaws' distal ends. :class:`LNDGeometry` varies the solids' dimensions (a real instrument
is not the model) while the joint axes stay where the kinematic model puts them; :func:`keypoint_local`
gives the keypoints on the varied surfaces. Part frames (``docs/conventions.md``): shaft = DH frame 4
(z distal, pitch pin along y4), wrist = DH frame 5 (x towards the jaw pivot, yaw pin along y5), jaw frames
= the tool-tip frame turned to each jaw (x along the pivot, z along the jaw, the left jaw opening
towards +y).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from surgcalib.data.synth.raycast import Convex, Cylinder, convex

#: Material indices (see ``scene.MATERIALS``).
SHAFT, STEEL, JAW = 0, 1, 2

_MM = 1e-3


def _mm(*v: float) -> tuple[float, ...]:
    return tuple(x * _MM for x in v)


@dataclass(frozen=True)
class LNDGeometry:
    """Dimensions of the instrument's solids and painted dots (m); the defaults are the model's.

    Attributes:
        shaft_radius: radius of the shaft tube (the shaft dots sit on it).
        clevis_radius: radius of the proximal clevis at the shaft's end.
        clevis_length: how far the clevis reaches behind the pitch axis (where the tube starts).
        clevis_pin_radius: radius of the clevis prongs' rounded ends about the pitch pin.
        wrist_radius: radius of the wrist link about its own x axis.
        wrist_half_width: half its width along the yaw pin (the wrist dots sit on these faces).
        wrist_half_height: half its height across the pin.
        wrist_length: how far the wrist body reaches behind the pitch axis.
        yaw_prong_radius: radius of the wrist prongs' rounded ends about the yaw pin.
        jaw_length: jaw pivot to jaw tip (the tips sit at the jaws' distal ends).
        jaw_width: each jaw's width at its root.
        shaft_dot_z: ``[2]`` shaft dots (ids 1, 7) along the shaft axis (z4; negative = proximal).
        wrist_dot_x: ``[2]`` wrist dots (ids 2, 6) along the wrist axis (x5).
    """

    shaft_radius: float = 4.0 * _MM
    clevis_radius: float = 4.0 * _MM
    clevis_length: float = 4.0 * _MM
    clevis_pin_radius: float = 3.0 * _MM
    wrist_radius: float = 3.5 * _MM
    wrist_half_width: float = 2.8 * _MM
    wrist_half_height: float = 2.6 * _MM
    wrist_length: float = 2.6 * _MM
    yaw_prong_radius: float = 2.6 * _MM
    jaw_length: float = 10.2 * _MM
    jaw_width: float = 3.6 * _MM
    shaft_dot_z: tuple[float, float] = (-9.0 * _MM, -9.0 * _MM)
    wrist_dot_x: tuple[float, float] = (4.5 * _MM, 4.5 * _MM)


DEFAULT_GEOMETRY = LNDGeometry()

#: Yaw-pin axis position along the wrist's x (m): a joint axis of the kinematic model, never varied.
_YAW_PIN_X = 9.1 * _MM
#: Where the wrist's central body ends and its distal prongs begin (x5, m).
_WRIST_BODY_END = 6.4 * _MM
#: Inner face of the wrist prongs (|y5|, m): the jaws sit between them.
_PRONG_INNER = 1.9 * _MM


def _wrist_solids(g: LNDGeometry) -> list[Convex]:
    """Wrist link (DH frame 5): a central body plus the distal clevis prongs around the yaw pin."""
    w, h, back = g.wrist_half_width, g.wrist_half_height, g.wrist_length
    cyl = [Cylinder(0, g.wrist_radius)]
    out = [convex((-back, -w, -h), (_WRIST_BODY_END, w, h), cylinders=cyl, material=STEEL)]
    end = 11.7 * _MM + (g.yaw_prong_radius - DEFAULT_GEOMETRY.yaw_prong_radius)  # the pin + the radius
    for sgn in (1.0, -1.0):
        ylo, yhi = (_PRONG_INNER, w) if sgn > 0 else (-w, -_PRONG_INNER)
        out.append(convex((_WRIST_BODY_END, ylo, -h), (_YAW_PIN_X, yhi, h), cylinders=cyl, material=STEEL))
        out.append(convex((_YAW_PIN_X, ylo, -h), (end, yhi, h),
                          cylinders=[Cylinder(1, g.yaw_prong_radius, (_YAW_PIN_X, 0.0))], material=STEEL))
    return out


def _proximal_clevis(g: LNDGeometry) -> list[Convex]:
    """Proximal clevis at the shaft's end (shaft frame): two prongs holding the pitch pin (along y4)."""
    r, s = g.clevis_radius, g.clevis_radius / DEFAULT_GEOMETRY.clevis_radius
    cyl = Cylinder(2, r)
    out = [convex((-r, -r, -g.clevis_length), (r, r, -2.4 * _MM), cylinders=[cyl], material=STEEL)]
    for ylo, yhi in ((2.7 * _MM * s, r), (-r, -2.7 * _MM * s)):
        out.append(convex((-r, ylo, -2.4 * _MM), (r, yhi, 0.0), cylinders=[cyl], material=STEEL))
        out.append(convex((-r, ylo, 0.0), (r, yhi, g.clevis_pin_radius),
                          cylinders=[cyl, Cylinder(1, g.clevis_pin_radius)], material=STEEL))
    return out


def _jaw(sign: float, g: LNDGeometry) -> Convex:
    """One jaw in its jaw frame: tapered, 3.6 -> 2.3 mm wide, 1.9 -> 0.9 mm thick, tip at z = 10.2 mm
    (default dimensions; length and width scale the whole jaw along z and x)."""
    sz = g.jaw_length / DEFAULT_GEOMETRY.jaw_length
    sx = g.jaw_width / DEFAULT_GEOMETRY.jaw_width
    ylo, yhi = (0.0, 1.9) if sign > 0 else (-1.9, 0.0)
    taper = [(0.0, sign, 0.1 / sz, 1.9 * _MM), (1.0, 0.0, 0.065 * sx / sz, 1.8 * _MM * sx),
             (-1.0, 0.0, 0.065 * sx / sz, 1.8 * _MM * sx),
             (0.0, sign, -0.5 / sz, 2.2 * _MM)]  # the last bevels the jaw's outer root corner
    return convex((-1.8 * _MM * sx, ylo * _MM, -2.2 * _MM * sz), (1.8 * _MM * sx, yhi * _MM, 10.45 * _MM * sz),
                  extra_planes=taper, material=JAW)


@lru_cache(maxsize=16)
def part_solids(g: LNDGeometry = DEFAULT_GEOMETRY) -> dict[int, list[Convex]]:
    """Solids per part index of ``PARTS`` (0 shaft, 1 wrist, 2 jaw_left, 3 jaw_right), without the tube."""
    return {0: _proximal_clevis(g), 1: _wrist_solids(g), 2: [_jaw(1.0, g)], 3: [_jaw(-1.0, g)]}


def shaft_tube(length: float, g: LNDGeometry = DEFAULT_GEOMETRY) -> Convex:
    """The black shaft (shaft frame), from the clevis back ``length`` metres along -z."""
    r = g.shaft_radius
    return convex((-r, -r, -length), (r, r, -g.clevis_length), cylinders=[Cylinder(2, r)], material=SHAFT)


def instrument_solids(T_left_parts: np.ndarray, shaft_length: float,
                      g: LNDGeometry = DEFAULT_GEOMETRY) -> list[tuple[Convex, np.ndarray, int]]:
    """Every solid of one instrument with its pose: ``(solid, T_left_part [4, 4], part index)``.

    Args:
        T_left_parts: ``[4, 4, 4]`` part frames (shaft, wrist, jaw_left, jaw_right) in the left camera.
        shaft_length: visible shaft length behind the clevis (m), e.g. the distance to the RCM + margin.
        g: the instrument's dimensions.
    """
    out = [(shaft_tube(shaft_length, g), T_left_parts[0], 0)]
    for part, solids in part_solids(g).items():
        out.extend((s, T_left_parts[part], part) for s in solids)
    return out


def keypoint_local(g: LNDGeometry) -> np.ndarray:
    """``[7, 3]`` keypoints ids 1..7 in their frames (shaft, wrist, DH 6, jaw_left, jaw_right, wrist,
    shaft) on the surfaces of ``g``: shaft dots on the tube, wrist dots on the wrist's faces, the pivot
    dot on the yaw-pin end (just inside the face), the tips at the jaws' distal ends."""
    pivot = 2.75 * _MM * (g.wrist_half_width / DEFAULT_GEOMETRY.wrist_half_width)
    return np.array([
        [g.shaft_radius, 0.0, g.shaft_dot_z[0]],
        [g.wrist_dot_x[0], g.wrist_half_width, 0.0],
        [0.0, 0.0, pivot],
        [0.0, 0.0, g.jaw_length],
        [0.0, 0.0, g.jaw_length],
        [g.wrist_dot_x[1], -g.wrist_half_width, 0.0],
        [-g.shaft_radius, 0.0, g.shaft_dot_z[1]],
    ])


def keypoint_shift(g: LNDGeometry) -> np.ndarray:
    """``[7, 3]`` shift of each keypoint from the model's table (keypoint frames; zero at the default)."""
    return keypoint_local(g) - keypoint_local(DEFAULT_GEOMETRY)
