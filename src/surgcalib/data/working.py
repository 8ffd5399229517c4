"""The working geometry of a recording: native (ini-size) pixels -> the pixels everything else works in.

One mapping for points, masks and frames, so a label, a mask pixel and an image pixel that coincide in
the native image coincide at the working size too:

1. resize by ``(sx, sy) = size / native_size`` (anisotropic allowed) with the pixel-centre rule
   ``u' = sx (u + 0.5) - 0.5`` (the rule :meth:`StereoCamera.resized` scales ``K`` by): frames
   ``INTER_AREA``, masks by the nearest pixel centre (``INTER_NEAREST_EXACT``: plain ``INTER_NEAREST``
   is up to half a native pixel off that rule), points exactly;
2. with ``undistort``, undistort with the working-size ``K`` and the ini's distortion, keeping ``K``:
   frames bilinear and masks nearest through the same ``cv2.initUndistortRectifyMap`` maps, points
   by ``cv2.undistortPoints`` with ``P = K``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from surgcalib.data.stereo import StereoCamera
from surgcalib.data.video import FrameTransform
from surgcalib.errors import DataError

SIDES = ("left", "right")


@dataclass(frozen=True)
class WorkingGeometry:
    """Native -> working pixels of both cameras of one recording (picklable).

    Attributes:
        native_size: ``(W, H)`` of the files (the ini's ``res``).
        size: ``(W, H)`` working size.
        undistort: whether working images are undistorted.
        intrinsics: side -> ``(K, dist)`` at the working size, before undistortion.
        maps: side -> undistortion maps at the working size (empty without ``undistort``).
    """

    native_size: tuple[int, int]
    size: tuple[int, int]
    undistort: bool
    intrinsics: dict[str, tuple[np.ndarray, np.ndarray]]
    maps: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)

    @classmethod
    def of(cls, camera: StereoCamera, size: tuple[int, int], undistort: bool) -> WorkingGeometry:
        """The geometry of ``camera`` (at the native size) resized to ``size``, undistorted if asked."""
        size = (int(size[0]), int(size[1]))
        working = camera.resized(size)
        intrinsics = {"left": (np.asarray(working.K_left, np.float64), np.asarray(working.dist_left, np.float64)),
                      "right": (np.asarray(working.K_right, np.float64), np.asarray(working.dist_right, np.float64))}
        maps = {}
        if undistort:
            maps = {side: cv2.initUndistortRectifyMap(K, dist, None, K, size, cv2.CV_32FC1)
                    for side, (K, dist) in intrinsics.items()}
        return cls(tuple(camera.size), size, bool(undistort), intrinsics, maps)

    @property
    def scale(self) -> tuple[float, float]:
        """``(sx, sy)``: working over native size."""
        return self.size[0] / self.native_size[0], self.size[1] / self.native_size[1]

    def points(self, uv: np.ndarray, side: str = "left") -> np.ndarray:
        """``[..., 2]`` native pixels -> working pixels (NaN stays NaN)."""
        sx, sy = self.scale
        out = np.empty(np.shape(uv), dtype=np.float64)
        out[..., 0] = sx * (uv[..., 0] + 0.5) - 0.5
        out[..., 1] = sy * (uv[..., 1] + 0.5) - 0.5
        if self.undistort:
            K, dist = self.intrinsics[check_side(side)]
            flat = out.reshape(-1, 2)
            ok = np.all(np.isfinite(flat), axis=1)
            if ok.any():
                flat[ok] = cv2.undistortPoints(flat[ok].reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
            out = flat.reshape(out.shape)
        return out

    def mask(self, m: np.ndarray, side: str = "left", path: str | Path = "mask") -> np.ndarray:
        """``uint8 [H, W]`` native mask (``path`` names it in errors) -> working size, nearest pixel centre."""
        if (m.shape[1], m.shape[0]) != self.native_size:
            raise DataError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, expected the recording's image size "
                            f"{self.native_size[0]}x{self.native_size[1]}")
        return self._warp(m, side, cv2.INTER_NEAREST_EXACT, cv2.INTER_NEAREST).astype(np.uint8)

    def frame(self, img: np.ndarray, side: str = "left") -> np.ndarray:
        """Native RGB frame -> working size (``INTER_AREA``), undistorted (bilinear) when asked."""
        return self._warp(img, side, cv2.INTER_AREA, cv2.INTER_LINEAR)

    def frame_transform(self, side: str) -> FrameTransform:
        """:meth:`frame` of ``side`` as a frame source's (picklable) transform."""
        return partial(self.frame, side=check_side(side))

    def _warp(self, img: np.ndarray, side: str, resize: int, remap: int) -> np.ndarray:
        """Resize to the working size, then undistort: the one image path of frames and masks."""
        if self.size != self.native_size:
            img = cv2.resize(img, self.size, interpolation=resize)
        if self.undistort:
            mx, my = self.maps[check_side(side)]
            img = cv2.remap(img, mx, my, interpolation=remap)
        return img


def check_side(side: str) -> str:
    """``side`` when it is ``"left"`` or ``"right"``; :class:`DataError` otherwise."""
    if side not in SIDES:
        raise DataError(f"side must be 'left' or 'right', got {side!r}")
    return side
