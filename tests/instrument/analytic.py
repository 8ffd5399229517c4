"""Independent ground truth for the instrument tests: exact ray casting of convex part meshes.

Every procedural part is a convex solid, i.e. the intersection of the half-spaces of its hull faces,
so a camera ray hits it where its entry distance (largest over the faces it enters) is below its exit
distance (smallest over the faces it leaves). This gives the true silhouette and the visible part at
each pixel (the nearest hit), with no Gaussians, no splatting and no OpenCV involved.
"""

from __future__ import annotations

import numpy as np
import trimesh


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit-z ray directions through the pixel centres, ``[H, W, 3]`` (docs/conventions.md)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def ray_depth_convex(mesh: trimesh.Trimesh, T_cam_part: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Entry depth (camera z) of each ray into a convex mesh posed by ``T_cam_part``; inf for a miss."""
    hull = mesh.convex_hull
    R, t = T_cam_part[:3, :3], T_cam_part[:3, 3]
    normals = hull.face_normals @ R.T  # [F, 3], outward, camera frame
    offsets = np.einsum("fi,fi->f", normals, hull.triangles[:, 0] @ R.T + t)  # n . x <= d inside
    r = rays.reshape(-1, 3)
    nr = r @ normals.T  # [P, F]
    with np.errstate(divide="ignore", invalid="ignore"):
        tf = offsets[None] / nr
    t_in = np.where(nr < 0, tf, -np.inf).max(axis=1)
    t_out = np.where(nr > 0, tf, np.inf).min(axis=1)
    # Rays parallel to a face: inside iff 0 <= d (camera origin side).
    parallel_out = ((np.abs(nr) < 1e-15) & (offsets[None] < 0)).any(axis=1)
    t_in = np.maximum(t_in, 0.0)
    hit = (t_in <= t_out) & ~parallel_out
    return np.where(hit, t_in, np.inf).reshape(rays.shape[:-1])


def visible_parts(meshes: list[trimesh.Trimesh], T_cam_parts: np.ndarray, K: np.ndarray, width: int,
                  height: int) -> np.ndarray:
    """Index of the nearest part hit at each pixel, -1 where no part is hit, ``[H, W]``."""
    rays = pixel_rays(K, width, height)
    depth = np.stack([ray_depth_convex(m, T, rays) for m, T in zip(meshes, T_cam_parts)])
    idx = depth.argmin(axis=0)
    return np.where(np.isfinite(depth.min(axis=0)), idx, -1)
