"""Gaussians sampled on part surfaces: area-weighted points, flat discs facing the surface normal.

Every builder (procedural geometry, dVRK meshes, a user's meshes) ends here: given one surface mesh
per part, in that part's frame, it places ``n`` Gaussians on the surfaces at random points drawn
uniformly by area, each a flat disc (two equal in-plane standard deviations, a thin one along the
normal) sized to the local sample spacing so the discs tile the surface without holes.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import roma
import torch
import trimesh

from surgcalib.errors import SurgcalibError
from surgcalib.instrument.model import InstrumentModel
from surgcalib.instrument.sh import n_sh_coeffs, rgb_to_sh_dc
from surgcalib.kinematics import PARTS

__all__ = ["DEFAULT_COLORS", "DEFAULT_PART_WEIGHTS", "sample_surface", "disc_frames", "gaussians_on_meshes"]

#: Default colours (linear RGB in [0, 1]): a dark shaft, metallic grey wrist and jaws.
DEFAULT_COLORS: dict[str, tuple[float, float, float]] = {
    "shaft": (0.09, 0.09, 0.10),
    "wrist": (0.58, 0.58, 0.60),
    "jaw_left": (0.52, 0.52, 0.54),
    "jaw_right": (0.52, 0.52, 0.54),
}

#: Relative sample density per unit area. The small distal parts carry most of the pose information
#: (articulation, tips), so they get three times the shaft's density by default.
DEFAULT_PART_WEIGHTS: dict[str, float] = {"shaft": 1.0, "wrist": 3.0, "jaw_left": 3.0, "jaw_right": 3.0}


def sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points drawn uniformly by area on a triangle mesh, with the normals of their faces.

    Args:
        mesh: triangle mesh.
        n: number of points.
        rng: random generator (the same seed gives the same points).

    Returns:
        ``(points [n, 3], normals [n, 3])``; normals are unit face normals.
    """
    tri = np.asarray(mesh.triangles, dtype=np.float64)  # [F, 3, 3]
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    if tri.shape[0] == 0 or area.sum() <= 0:
        raise SurgcalibError("sample_surface: the mesh has no faces with positive area")
    face = rng.choice(len(area), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    points = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True).clip(1e-300)
    return points, normals


def disc_frames(normals: np.ndarray) -> np.ndarray:
    """Rotations whose third column is the given normal (disc axes in the first two).

    Args:
        normals: unit normals.  # [N, 3]

    Returns:
        Rotation matrices ``[t1, t2, n]``.  # [N, 3, 3]
    """
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(helper, normals)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    t2 = np.cross(normals, t1)
    return np.stack([t1, t2, normals], axis=-1)


def _allocate(areas: dict[str, float], weights: Mapping[str, float], n: int) -> dict[str, int]:
    """Split ``n`` over the parts in proportion to weighted area (largest remainder, >= 1 each)."""
    w = {p: areas[p] * float(weights.get(p, 1.0)) for p in areas}
    total = sum(w.values())
    raw = {p: n * w[p] / total for p in w}
    counts = {p: max(1, int(np.floor(raw[p]))) for p in w}
    for p in sorted(w, key=lambda p: raw[p] - np.floor(raw[p]), reverse=True):
        if sum(counts.values()) >= n:
            break
        counts[p] += 1
    return counts


def _check_options(meshes: Mapping[str, trimesh.Trimesh], n_gaussians: int, opacity: float, flatness: float) -> None:
    """SurgcalibError naming the first of :func:`gaussians_on_meshes`' arguments that is out of range."""
    missing = [p for p in PARTS if p not in meshes]
    if missing:
        raise SurgcalibError(f"gaussians_on_meshes: expected a mesh for every part {PARTS}, missing {missing}")
    if n_gaussians < len(PARTS):
        raise SurgcalibError(f"gaussians_on_meshes: n_gaussians must be >= {len(PARTS)}, got {n_gaussians}")
    if not 0.0 < opacity < 1.0:
        raise SurgcalibError(f"gaussians_on_meshes: opacity must be in (0, 1), got {opacity}")
    if not 0.0 < flatness <= 1.0:
        raise SurgcalibError(f"gaussians_on_meshes: flatness must be in (0, 1], got {flatness}")


def gaussians_on_meshes(meshes: Mapping[str, trimesh.Trimesh], n_gaussians: int = 20000, *, seed: int = 0,
                        colors: Mapping[str, tuple[float, float, float]] | None = None,
                        part_weights: Mapping[str, float] | None = None, opacity: float = 0.95,
                        size_factor: float = 0.7, inset: float = 0.5, flatness: float = 0.1, sh_degree: int = 0,
                        metadata: dict | None = None) -> InstrumentModel:
    """Build an :class:`InstrumentModel` by sampling flat Gaussians on one mesh per part.

    Args:
        meshes: ``{part: mesh in that part's frame}``, metres; every part of :data:`PARTS`.
        n_gaussians: total number of Gaussians, split by weighted area.
        seed: seed of the sampling (same seed, same model).
        colors: RGB per part, [0, 1]; :data:`DEFAULT_COLORS` where missing.
        part_weights: relative density per part; :data:`DEFAULT_PART_WEIGHTS` where missing.
        opacity: initial opacity of every Gaussian.
        size_factor: in-plane standard deviation in units of the part's mean sample spacing
            ``sqrt(area / n_part)``. 0.7 leaves no holes at 20k Gaussians on the LND.
        inset: centres sit this many in-plane standard deviations inside the surface (along the
            inward normal), against the widening of the silhouette by splats composited over many
            layers at its edge (``docs/decisions/0021-gaussian-surface-inset.md``).
        flatness: normal standard deviation relative to the in-plane one (0 < flatness <= 1).
        sh_degree: SH degree of the colour (higher bands start at zero).
        metadata: recorded in the model (and its PLY header).

    Returns:
        The model, float32 on the CPU.
    """
    _check_options(meshes, n_gaussians, opacity, flatness)
    colors = {**DEFAULT_COLORS, **(colors or {})}
    weights = {**DEFAULT_PART_WEIGHTS, **(part_weights or {})}
    rng = np.random.default_rng(seed)
    areas = {p: float(meshes[p].area) for p in PARTS}
    counts = _allocate(areas, weights, n_gaussians)
    means, rots, scales, rgb, parts = [], [], [], [], []
    for i, p in enumerate(PARTS):
        k = counts[p]
        pts, nrm = sample_surface(meshes[p], k, rng)
        s = size_factor * np.sqrt(areas[p] / k)
        means.append(pts - inset * s * nrm)
        rots.append(disc_frames(nrm))
        scales.append(np.tile([s, s, s * flatness], (k, 1)))
        rgb.append(np.tile(colors[p], (k, 1)))
        parts.append(np.full(k, i))
    R = torch.from_numpy(np.concatenate(rots))
    quats = roma.rotmat_to_unitquat(R)
    n = quats.shape[0]
    sh = torch.zeros(n, n_sh_coeffs(sh_degree), 3, dtype=torch.float64)
    sh[:, 0] = rgb_to_sh_dc(torch.from_numpy(np.concatenate(rgb)))
    logit = float(np.log(opacity / (1.0 - opacity)))
    model = InstrumentModel(
        means=torch.from_numpy(np.concatenate(means)),
        quats=quats,
        log_scales=torch.from_numpy(np.log(np.concatenate(scales))),
        opacity_logits=torch.full((n,), logit, dtype=torch.float64),
        sh=sh,
        part_index=torch.from_numpy(np.concatenate(parts)).to(torch.int64),
        metadata={**(metadata or {}), "seed": seed, "n_gaussians": n, "counts": counts},
    )
    return model.to(dtype=torch.float32)
