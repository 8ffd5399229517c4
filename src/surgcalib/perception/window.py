"""The tip refiner's windows: affine maps of the frame into a square window and back.

A window is ``cv2.warpAffine`` of the frame under a 2x3 map ``A``: ``window px = A @ [u, v, 1]`` in
pixel-centre coordinates (``docs/conventions.md``). The refiner works on the frame resized to its zoom
times the main network's input size (:func:`frame_size`), where a window pixel is ``base_scale`` frame
pixels (:func:`frame_scale`).
"""

from __future__ import annotations

import cv2
import numpy as np

from surgcalib.perception.tipnet import TipRefinerConfig


def window_affine(centre: np.ndarray, scale: float, angle: float, size: int) -> np.ndarray:
    """The 2x3 map frame pixels -> window pixels: ``scale`` window px per frame px, rotated by
    ``angle`` (rad) about ``centre`` (frame px), which lands on the window's centre."""
    c = (size - 1) / 2.0
    R = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    t = np.array([c, c]) - R @ np.asarray(centre, dtype=np.float64)
    return np.concatenate([R, t[:, None]], 1)


def apply_affine(A: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Points ``[..., 2]`` through a 2x3 affine."""
    return uv @ A[:, :2].T + A[:, 2]


def invert_affine(A: np.ndarray) -> np.ndarray:
    """The inverse of a 2x3 affine."""
    Ri = np.linalg.inv(A[:, :2])
    return np.concatenate([Ri, (-Ri @ A[:, 2])[:, None]], 1)


def crop(image: np.ndarray, A: np.ndarray, size: int) -> np.ndarray:
    """The window of ``image`` under ``A`` (bilinear, black outside the frame)."""
    return cv2.warpAffine(image, A, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def mask_window(arm_mask: np.ndarray, A: np.ndarray, zoom: float, size: int, blur: float = 0.0) -> np.ndarray:
    """The window under ``A`` (a map of the refiner's frame) of an arm's mask ``[h, w]`` in [0, 1] given
    at the main network's input size, i.e. ``zoom`` times smaller than that frame, after a Gaussian blur
    of std ``blur`` input px; ``uint8 [S, S]``."""
    # input px -> frame px under the pixel-centre rule: u_f = zoom * u + (zoom - 1) / 2
    up = np.array([[zoom, 0.0, (zoom - 1) / 2], [0.0, zoom, (zoom - 1) / 2], [0.0, 0.0, 1.0]])
    m = np.asarray(arm_mask, dtype=np.float32)
    if blur > 0:
        m = cv2.GaussianBlur(m, (0, 0), blur, borderType=cv2.BORDER_CONSTANT)
    m = crop(m, A @ up, size)
    return np.clip(np.rint(m * 255.0), 0, 255).astype(np.uint8)


def frame_size(config: TipRefinerConfig, input_size: tuple[int, int]) -> tuple[int, int]:
    """The frame size (W, H) the refiner works on: its zoom times the main network's input size."""
    return round(input_size[0] * config.zoom), round(input_size[1] * config.zoom)


def frame_scale(config: TipRefinerConfig, input_width: int, frame_width: int) -> float:
    """Window pixels per frame pixel for a frame ``frame_width`` wide behind a main input ``input_width`` wide."""
    return config.zoom * input_width / frame_width
