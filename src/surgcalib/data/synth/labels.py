"""The twin's annotations: SurgPose keypoint labels and bounding boxes, with a human labeller's flaws.

Labels are the true projected (distorted) keypoint positions of each camera, plus labelling noise
(``sigma_px``, four times larger on the first frame), rounded to whole pixels; ``null`` when the dot is
occluded (a ray cast from the camera hits something more than ``tol`` in front of it) or out of the image;
the two tips of an arm swapped on ~5 % of frames, independently per camera; the second dots (index 6
and 7 of each arm: PSM1's ids 6, 7) labelled only on a few frames. Ids per arm (:mod:`surgcalib.arms`):
``docs/conventions.md``; which dot of a pair gets
the lower id may follow another convention (:func:`dot_order`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surgcalib.arms import ARM_ID_OFFSETS

#: Occlusion tolerance per keypoint index (m): the tips and the pivot sit at edges, the dots on faces
#: (a tip is never hidden by its own jaw: see ``Scene.visible``).
OCCLUSION_TOL = np.array([1.0, 1.0, 1.2, 1.5, 1.5, 1.0, 1.0]) * 1e-3
#: The painted dot pairs by keypoint index and name: shaft ids 1/7, wrist ids 2/6 (PSM1's; other arms + offset).
DOT_PAIRS = {"shaft": (0, 6), "wrist": (1, 5)}


@dataclass(frozen=True)
class LabelStyle:
    """How a labeller behaves.

    Attributes:
        sigma_px: labelling noise (px, per coordinate).
        first_frame_factor: noise multiplier on frame 0.
        swap_rate: share of frames with the two tips swapped (per camera and arm).
        extra_rate: share of frames on which the second dots (index 6/7) are labelled when visible.
    """

    sigma_px: float = 0.7
    first_frame_factor: float = 4.0
    swap_rate: float = 0.05
    extra_rate: float = 0.04


@dataclass
class FrameLabels:
    """One camera's labels of one frame: keypoint id -> ``[x, y]`` or ``None``; and what was done."""

    points: dict[int, list[float] | None]
    swapped: list[str]


def label_frame(arm_uv: dict[str, np.ndarray], arm_visible: dict[str, np.ndarray], size: tuple[int, int],
                frame: int, style: LabelStyle, rng: np.random.Generator) -> FrameLabels:
    """Labels of one frame from the true pixel positions ``[7, 2]`` and visibility ``[7]`` per arm."""
    W, H = size
    points: dict[int, list[float] | None] = {}
    swapped = []
    sigma = style.sigma_px * (style.first_frame_factor if frame == 0 else 1.0)
    for arm, uv in arm_uv.items():
        vis = arm_visible[arm].copy()
        noisy = uv + rng.standard_normal(uv.shape) * sigma
        r = np.round(noisy)
        inside = (r[:, 0] >= 0) & (r[:, 0] <= W - 1) & (r[:, 1] >= 0) & (r[:, 1] <= H - 1)
        vis &= inside & np.isfinite(uv).all(1)
        if rng.uniform() < style.swap_rate:
            r[[3, 4]] = r[[4, 3]]
            vis[[3, 4]] = vis[[4, 3]]
            swapped.append(arm)
        extra = rng.uniform() < style.extra_rate
        for k in range(7):
            kid = k + 1 + ARM_ID_OFFSETS[arm]
            if k >= 5 and not (extra and vis[k]):
                continue  # the second dots are labelled on a few frames only
            points[kid] = [float(r[k, 0]), float(r[k, 1])] if vis[k] else None
    return FrameLabels(points=dict(sorted(points.items())), swapped=swapped)


def dot_order(keypoints: np.ndarray, origin: np.ndarray, facing: bool, swap: bool) -> np.ndarray:
    """The keypoint index ``[7]`` a labeller gives each id of one arm: id ``k + 1`` (+ the arm's offset)
    goes to keypoint ``order[k]``.

    Args:
        keypoints: ``[7, 3]`` the arm's keypoints (m, any frame shared with ``origin``).
        origin: ``[3]`` the camera's centre.
        facing: the lower id of each pair goes to the dot nearer the camera (else the table's azimuth).
        swap: the labeller then swaps the ids of both pairs.
    """
    order = np.arange(len(keypoints))
    dist = np.linalg.norm(keypoints - origin, axis=1)
    for i, j in DOT_PAIRS.values():
        if (facing and dist[j] < dist[i]) != swap:
            order[i], order[j] = j, i
    return order


def bbox(mask: np.ndarray, label: int) -> list[int] | None:
    """``[x, y, w, h]`` (integer pixels, top-left corner) of the pixels equal to ``label``, or None."""
    ys, xs = np.nonzero(mask == label)
    if len(xs) == 0:
        return None
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1]
