"""Analytic Large Needle Driver geometry for the twin: convex solids in the instrument's part frames.

Dimensions follow ``../shared/docs/dvrk-kinematics.md`` (8 mm shaft, 9.1 mm pitch-to-yaw link, 10.2 mm
jaws) and put every keypoint of ``docs/conventions.md`` on a surface: the shaft dots on the shaft
(radius 4 mm), the wrist dots on the wrist link's faces (|y5| = 2.8 mm), the pivot dot on the yaw-pin end,
the tips at the jaws' distal ends. Part frames (``docs/conventions.md``): shaft = DH frame 4 (z distal,
pitch pin along y4), wrist = DH frame 5 (x towards the jaw pivot, yaw pin along y5), jaw frames = the
tool-tip frame turned to each jaw (x along the pivot, z along the jaw, the left jaw opening towards +y).
"""

from __future__ import annotations

import numpy as np

from surgcalib.data.synth.raycast import Convex, Cylinder, convex

#: Material indices (see ``scene.MATERIALS``).
SHAFT, STEEL, JAW = 0, 1, 2

_MM = 1e-3


def _mm(*v: float) -> tuple[float, ...]:
    return tuple(x * _MM for x in v)


def _wrist_solids() -> list[Convex]:
    """Wrist link (DH frame 5): a central body plus the distal clevis prongs around the yaw pin."""
    out = [convex(_mm(-2.6, -2.8, -2.6), _mm(6.4, 2.8, 2.6), cylinders=[Cylinder(0, 3.5 * _MM)], material=STEEL)]
    for sgn in (1.0, -1.0):
        ylo, yhi = (1.9, 2.8) if sgn > 0 else (-2.8, -1.9)
        out.append(convex(_mm(6.4, ylo, -2.6), _mm(9.1, yhi, 2.6), cylinders=[Cylinder(0, 3.5 * _MM)],
                          material=STEEL))
        out.append(convex(_mm(9.1, ylo, -2.6), _mm(11.7, yhi, 2.6),
                          cylinders=[Cylinder(1, 2.6 * _MM, (9.1 * _MM, 0.0))], material=STEEL))
    return out


def _proximal_clevis() -> list[Convex]:
    """Proximal clevis at the shaft's end (shaft frame): two prongs holding the pitch pin (along y4)."""
    out = [convex(_mm(-4.0, -4.0, -4.0), _mm(4.0, 4.0, -2.4), cylinders=[Cylinder(2, 4.0 * _MM)], material=STEEL)]
    for ylo, yhi in ((2.7, 4.0), (-4.0, -2.7)):
        out.append(convex(_mm(-4.0, ylo, -2.4), _mm(4.0, yhi, 0.0), cylinders=[Cylinder(2, 4.0 * _MM)],
                          material=STEEL))
        out.append(convex(_mm(-4.0, ylo, 0.0), _mm(4.0, yhi, 3.0),
                          cylinders=[Cylinder(2, 4.0 * _MM), Cylinder(1, 3.0 * _MM)], material=STEEL))
    return out


def _jaw(sign: float) -> Convex:
    """One jaw in its jaw frame: tapered, 3.6 -> 2.3 mm wide, 1.9 -> 0.9 mm thick, tip at z = 10.2 mm."""
    ylo, yhi = (0.0, 1.9) if sign > 0 else (-1.9, 0.0)
    taper = [(0.0, sign, 0.1, 1.9 * _MM), (1.0, 0.0, 0.065, 1.8 * _MM), (-1.0, 0.0, 0.065, 1.8 * _MM),
             (0.0, sign, -0.5, 2.2 * _MM)]  # the last bevels the jaw's outer root corner
    return convex(_mm(-1.8, ylo, -2.2), _mm(1.8, yhi, 10.45), extra_planes=taper, material=JAW)


#: Solids per part index of ``PARTS`` (0 shaft, 1 wrist, 2 jaw_left, 3 jaw_right), without the shaft tube.
PART_SOLIDS: dict[int, list[Convex]] = {
    0: _proximal_clevis(),
    1: _wrist_solids(),
    2: [_jaw(1.0)],
    3: [_jaw(-1.0)],
}


def shaft_tube(length: float) -> Convex:
    """The black shaft (shaft frame), from the clevis back ``length`` metres along -z."""
    return convex((-4.0 * _MM, -4.0 * _MM, -length), (4.0 * _MM, 4.0 * _MM, -4.0 * _MM),
                  cylinders=[Cylinder(2, 4.0 * _MM)], material=SHAFT)


def instrument_solids(T_left_parts: np.ndarray, shaft_length: float) -> list[tuple[Convex, np.ndarray, int]]:
    """Every solid of one instrument with its pose: ``(solid, T_left_part [4, 4], part index)``.

    Args:
        T_left_parts: ``[4, 4, 4]`` part frames (shaft, wrist, jaw_left, jaw_right) in the left camera.
        shaft_length: visible shaft length behind the clevis (m), e.g. the distance to the RCM + margin.
    """
    out = [(shaft_tube(shaft_length), T_left_parts[0], 0)]
    for part, solids in PART_SOLIDS.items():
        out.extend((s, T_left_parts[part], part) for s in solids)
    return out
