"""Step 2 of the method: the remote centre of motion (RCM) from the shaft centrelines.

Each frame's shaft centreline in the camera is the origin of ``T_cam_shaft`` with the direction of its
z column (docs/conventions.md). p_rcm minimises the sum of squared orthogonal distances to the lines;
lines with a large residual are dropped and the point re-solved
(:func:`surgcalib.geometry.lines.intersect_lines`). The phase-2 RCM loss uses :func:`line_distance_sq`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from surgcalib.geometry.lines import intersect_lines


@dataclass
class RCMEstimate:
    """p_rcm ``[3]`` (camera frame, m), per-line residuals ``[N]`` (m) and the inlier mask ``[N]``."""

    point: np.ndarray
    residuals: np.ndarray
    inliers: np.ndarray


def shaft_lines(T_cam_shaft: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Origins ``[..., 3]`` and unit directions ``[..., 3]`` of the shaft centrelines."""
    return T_cam_shaft[..., :3, 3], T_cam_shaft[..., :3, 2]


def estimate_rcm(T_cam_shaft: np.ndarray | torch.Tensor, weights: np.ndarray | None = None,
                 threshold: float = 0.004, max_iters: int = 10) -> RCMEstimate:
    """Least-squares intersection of the shaft lines of ``T_cam_shaft [N, 4, 4]`` with outlier rejection.

    Args:
        threshold: lines farther than this (m) from the current estimate are outliers.
    """
    T = torch.as_tensor(np.asarray(T_cam_shaft, dtype=np.float64))
    o, d = shaft_lines(T)
    w = None if weights is None else torch.as_tensor(np.asarray(weights, dtype=np.float64))
    res = intersect_lines(o, d, weights=w, threshold=threshold, max_iters=max_iters)
    return RCMEstimate(np.asarray(res.point, dtype=np.float64).reshape(3),
                       np.asarray(res.residuals, dtype=np.float64).reshape(-1),
                       np.asarray(res.inliers, dtype=bool).reshape(-1))


def line_distance_sq(T_cam_shaft: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    """Squared orthogonal distance ``[...]`` (m²) from ``point [3]`` to each shaft centreline."""
    o, d = shaft_lines(T_cam_shaft)
    d = d / d.norm(dim=-1, keepdim=True)
    v = point - o
    perp = v - (v * d).sum(-1, keepdim=True) * d
    return (perp * perp).sum(-1)
