"""Independent ground truth for the instrument tests: exact ray casting of convex part meshes.

Every procedural part is a convex solid, i.e. the intersection of the half-spaces of its hull faces,
so a camera ray hits it where its entry distance (largest over the faces it enters) is below its exit
distance (smallest over the faces it leaves). This gives the true silhouette and the visible part at
each pixel (the nearest hit), with no Gaussians and no splatting. (OpenCV only prunes the rays: a
part can only be hit inside the 2D hull of its projected vertices, dilated by 2 px for safety.)
"""

from __future__ import annotations

import cv2
import numpy as np
import trimesh


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit-z ray directions through the pixel centres, ``[H, W, 3]`` (docs/conventions.md)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def _candidates(hull: trimesh.Trimesh, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape: tuple) -> np.ndarray:
    v = hull.vertices @ R.T + t
    if (v[:, 2] <= 1e-6).any():
        return np.ones(shape, bool)  # crosses the camera plane: cast every ray
    uv = v[:, :2] / v[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    mask = np.zeros(shape, np.uint8)
    poly = cv2.convexHull(np.round(uv * 16).astype(np.int32))
    cv2.fillConvexPoly(mask, poly, 1, lineType=cv2.LINE_8, shift=4)
    return cv2.dilate(mask, np.ones((5, 5), np.uint8)).astype(bool)


def ray_depth_convex(mesh: trimesh.Trimesh, T_cam_part: np.ndarray, rays: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Entry depth (camera z) of each ray into a convex mesh posed by ``T_cam_part``; inf for a miss."""
    hull = mesh.convex_hull
    R, t = T_cam_part[:3, :3], T_cam_part[:3, 3]
    normals = hull.face_normals @ R.T  # [F, 3], outward, camera frame
    offsets = np.einsum("fi,fi->f", normals, hull.triangles[:, 0] @ R.T + t)  # n . x <= d inside
    cand = _candidates(hull, R, t, K, rays.shape[:-1])
    r = rays[cand]
    nr = r @ normals.T  # [P, F]
    with np.errstate(divide="ignore", invalid="ignore"):
        tf = offsets[None] / nr
    t_in = np.where(nr < 0, tf, -np.inf).max(axis=1)
    t_out = np.where(nr > 0, tf, np.inf).min(axis=1)
    # Rays parallel to a face: inside iff 0 <= d (camera origin side).
    parallel_out = ((np.abs(nr) < 1e-15) & (offsets[None] < 0)).any(axis=1)
    t_in = np.maximum(t_in, 0.0)
    hit = (t_in <= t_out) & ~parallel_out
    depth = np.full(rays.shape[:-1], np.inf)
    depth[cand] = np.where(hit, t_in, np.inf)
    return depth


def visible_parts(meshes: list[trimesh.Trimesh], T_cam_parts: np.ndarray, K: np.ndarray, width: int,
                  height: int) -> np.ndarray:
    """Index of the nearest part hit at each pixel, -1 where no part is hit, ``[H, W]``."""
    rays = pixel_rays(K, width, height)
    depth = np.stack([ray_depth_convex(m, T, rays, K) for m, T in zip(meshes, T_cam_parts)])
    idx = depth.argmin(axis=0)
    return np.where(np.isfinite(depth.min(axis=0)), idx, -1)
