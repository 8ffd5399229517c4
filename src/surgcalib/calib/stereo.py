"""The right view of the stereo pair in the render-and-compare refinement (``views: stereo``).

A left-only refinement sees the instrument's depth only through its apparent size, so a pose can slide
along the viewing ray at little cost; the right camera sees the same instrument from a baseline away,
and its silhouette and keypoints fix that depth. The instrument pose stays one ``T_cam_shaft`` in the
left camera; the right view is rendered from ``T_right_left · T_cam_shaft`` with
``T_right_left = [R | T]`` of the recording's stereo calibration (``X_right = R @ X_left + T``,
docs/conventions.md) and compared with the right masks and keypoints at the same render size. The
hand-eye fit that follows is unchanged: one ``T_cam_base`` per arm into the left camera.

- :func:`resolve_views`: which views a calibration uses (``views: auto|left|stereo``) and why.
- :class:`StereoInputs`: what the recording offers of the right view (extrinsics, intrinsics, masks,
  keypoints), at the working size.
- :class:`RightView`: the right view as an :class:`~surgcalib.calib.problem.ArmProblem` uses it.
- :func:`to_right`, :func:`project_right`: left-camera poses and points seen by the right camera.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from surgcalib.data.stereo import StereoCamera
from surgcalib.errors import ConfigError, DataError
from surgcalib.geometry.camera import project_points
from surgcalib.geometry.se3 import make_T
from surgcalib.geometry.triangulate import triangulate_points


def T_right_left(R: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``[4, 4]`` the left-camera → right-camera transform of a stereo pair (``X_right = R X_left + T``)."""
    return make_T(np.asarray(R, np.float64), np.asarray(T, np.float64).reshape(3))


def to_right(T_rl: torch.Tensor, T_left: torch.Tensor) -> torch.Tensor:
    """Left-camera poses ``[..., 4, 4]`` as seen by the right camera (``T_right_left @ T_left``)."""
    return T_rl.to(T_left.dtype) @ T_left


def project_right(p_left: torch.Tensor, T_rl: torch.Tensor, K_right: torch.Tensor) -> torch.Tensor:
    """Pixels ``[..., N, 2]`` in the right image of left-camera points ``p_left [..., N, 3]`` (pinhole)."""
    T = T_rl.to(p_left.dtype)
    return project_points(p_left @ T[:3, :3].T + T[:3, 3], K_right.to(p_left.dtype))


@dataclass
class StereoInputs:
    """What the recording offers of the right view, at the working size (undistorted like the left).

    Attributes:
        camera: the :class:`~surgcalib.data.stereo.StereoCamera` at the working size (zero distortion).
        mask_fn: ``n -> uint8 [H, W]`` right mask (0 background, value = arm number) or None (no right
            silhouette term).
        kp: ``[N, 14, 2]`` right keypoints (NaN = missing) or None (no right keypoint or depth term).
        reason: why the calibration uses both views, in words.
    """

    camera: StereoCamera
    mask_fn: Callable[[int], np.ndarray | None] | None
    kp: np.ndarray | None
    reason: str

    @property
    def T_right_left(self) -> np.ndarray:
        """``[4, 4]`` left → right camera (m)."""
        return T_right_left(self.camera.R, self.camera.T)

    @property
    def K_right(self) -> np.ndarray:
        return np.asarray(self.camera.K_right, np.float64)

    def summary(self) -> dict[str, Any]:
        """JSON-ready account for ``calibration.json``: the views, the right terms used and why."""
        return {"views": "stereo", "right_silhouette": self.mask_fn is not None,
                "right_keypoints": self.kp is not None, "reason": self.reason}


def triangulated_keypoints(camera: StereoCamera, kp_left: np.ndarray, kp_right: np.ndarray) -> np.ndarray:
    """``[F, 7, 3]`` the loss keypoints (pivot 3, tips 4 and 5) of one arm triangulated in the left camera
    from ``[F, 7, 2]`` left and right pixels at ``camera``'s size (NaN where not labelled in both views or
    behind a camera). The tips are paired across the views as the evaluation pairs them (either view's tip
    labels may be swapped: :func:`surgcalib.eval.tips.triangulate_tips`); the order of the left tips is kept."""
    from surgcalib.eval.tips import triangulate_tips

    F = len(kp_left)
    out = np.full((F, 7, 3), np.nan)
    piv = np.isfinite(kp_left[:, 2]).all(-1) & np.isfinite(kp_right[:, 2]).all(-1)
    if piv.any():
        out[piv, 2] = np.asarray(triangulate_points(camera.P_left, camera.P_right, kp_left[piv, 2],
                                                    kp_right[piv, 2], refine=True))
    tips = np.isfinite(kp_left[:, 3:5]).all((-1, -2)) & np.isfinite(kp_right[:, 3:5]).all((-1, -2))
    if tips.any():
        out[tips, 3:5] = triangulate_tips(camera, kp_left[tips, 3:5], kp_right[tips, 3:5])
    out[~(out[..., 2] > 0)] = np.nan
    return out


@dataclass
class RightView:
    """The right view in one arm's problem: its render camera, the extrinsics, what it observes.

    The silhouette may be rendered and compared at a fraction of the render size (``stereo.render_scale``):
    the mask's area normalises L_silh, so the term reads the same at any size, and the right render, its
    backward and the loss cost about that fraction squared; the keypoints stay at the render size.

    Attributes:
        camera: the :class:`surgcalib.render.PinholeCamera` of the right camera at the silhouette's size.
        T_right_left: ``[4, 4]`` float64 left → right camera.
        kp: ``[N, 7, 2]`` this arm's right keypoints at the render size (NaN = missing), or None.
        mask, valid: ``[N, h, w]`` float32 right mask of the arm and 0 on the other arm's pixels at
            ``camera``'s size, or None.
        tri: ``[N, 7, 3]`` the loss keypoints triangulated from both views' keypoints (left camera, m;
            NaN = not in both), or None (no depth term).
        weight: factor on the right image terms (``stereo.weight``).
        depth, depth_scale: weight of L_depth and its scale (m).
        K_keypoints: ``[3, 3]`` intrinsics of ``kp`` (the render size) when ``camera`` has another size;
            None: ``camera``'s.
    """

    camera: Any
    T_right_left: torch.Tensor
    kp: torch.Tensor | None
    mask: torch.Tensor | None
    valid: torch.Tensor | None
    tri: torch.Tensor | None = None
    weight: float = 1.0
    depth: float = 1.0
    depth_scale: float = 0.002
    K_keypoints: torch.Tensor | None = None

    @property
    def K(self) -> torch.Tensor:
        """``[3, 3]`` float64 intrinsics the right keypoints are projected with (the render size)."""
        K = self.camera.K if self.K_keypoints is None else self.K_keypoints
        return torch.as_tensor(K, dtype=torch.float64)


def resolve_views(views: str, method: str, recording, kp_right: np.ndarray | None,
                  mask_right_fn: Callable[[int], np.ndarray | None] | None) -> tuple[StereoInputs | None, str]:
    """The right view a calibration uses (None: left only) and why, for ``views`` of the config.

    ``auto`` is stereo for the surgcalib method when the recording has right frames and at least one right
    observation (masks or keypoints); ``stereo`` requires a right observation; ``left`` never uses it.

    Args:
        views: ``auto``, ``left`` or ``stereo``.
        method: the calibration method (pnp-kabsch renders nothing and is left-only).
        recording: the :class:`surgcalib.data.Recording` (its ``camera`` at the working size, undistorted).
        kp_right: ``[N, 14, 2]`` right keypoints at the working size, or None.
        mask_right_fn: ``n -> uint8 [H, W]`` right masks at the working size, or None.
    Raises:
        ConfigError: ``stereo`` with the pnp-kabsch method; DataError: ``stereo`` without right observations.
    """
    if views == "left":
        return None, "views: left (the config)"
    if method != "surgcalib":
        if views == "stereo":
            raise ConfigError(f"views: stereo needs the surgcalib method (the {method} method renders nothing)")
        return None, f"views: left (the {method} method renders nothing)"
    has_kp = kp_right is not None and bool(np.isfinite(kp_right).any())
    what = [w for w, ok in (("right masks", mask_right_fn is not None), ("right keypoints", has_kp)) if ok]
    if not what:
        if views == "stereo":
            raise DataError(f"{recording.folder}: views: stereo needs right observations: masks_right/ "
                            "(or --masks-right DIR) or right keypoints (keypoints_right.yaml or --keypoints-right)")
        return None, "views: left (auto: no right masks or keypoints)"
    if views == "auto" and not recording.has_frames("right"):
        return None, "views: left (auto: the recording has no right frames)"
    reason = f"views: stereo ({views}: {' and '.join(what)} through the stereo calibration)"
    return StereoInputs(recording.camera, mask_right_fn, kp_right if has_kp else None, reason), reason
