"""Rendering and labelling the frames of one twin video (what :func:`~.writer.write_video` loops over).

:class:`Views` renders frame ``n`` of one camera and labels it, each from its own random stream (so the
labels do not depend on whether images are made); :class:`Found` collects what the frames gave (labels,
boxes, visibility, the labeller's swaps) for :mod:`.files`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from surgcalib.data.synth.files import VideoLabels
from surgcalib.data.synth.labels import (
    DOT_PAIRS,
    OCCLUSION_TOL,
    bbox,
    dot_order,
    label_frame,
)
from surgcalib.data.synth.motion import FPS
from surgcalib.data.synth.scene import ArmState, finish, noise_bank
from surgcalib.data.synth.session import Session, VideoTruth
from surgcalib.data.synth.world import ConventionsAxis
from surgcalib.errors import SurgcalibError

#: The two cameras, in the order of the ``si`` index.
SIDES = ("left", "right")
#: Arms in the order of the labeller's per-arm pair-swap draws (a new arm appends; the others keep theirs).
_SWAP_DRAW_ORDER = ("PSM1", "PSM3", "PSM2")


def image_motion(uv: np.ndarray, n: int, exposure: float = 0.5) -> np.ndarray:
    """Pixel motion ``[2]`` of a track ``uv [N, 2]`` during the exposure of frame ``n`` (``exposure`` in
    frame intervals)."""
    a, b = max(n - 1, 0), min(n + 1, len(uv) - 1)
    if b == a:
        return np.zeros(2)
    return exposure * (uv[b] - uv[a]) / (b - a)


def label_order(session: Session, truth: dict[str, VideoTruth], video: int, n: int, si: int) -> dict[str, np.ndarray]:
    """Per arm, the keypoint each id is given on frame ``n`` of camera ``si`` (the world's conventions:
    the dots' azimuth or the one facing the camera; the labeller's swaps per video or per frame, each
    from its own stream)."""
    conv = session.world.conventions
    if conv == ConventionsAxis():
        return {a: np.arange(7) for a in session.arms}
    if conv.pair_swap == "none":
        draw = np.ones(len(_SWAP_DRAW_ORDER))
    else:
        key = [session.seed, 7, 1, video] if conv.pair_swap == "video" else [session.seed, 7, 2, video, n, si]
        draw = np.random.default_rng(np.random.SeedSequence(key)).uniform(size=len(_SWAP_DRAW_ORDER))
    origin = session.scene.grids[SIDES[si]].origin
    return {a: dot_order(truth[a].keypoints[n], origin, conv.dots == "facing",
                         bool(draw[_SWAP_DRAW_ORDER.index(a)] < conv.swap_rate)) for a in session.arms}


def video_writers(folder: Path, session: Session) -> dict[str, cv2.VideoWriter]:
    """The two cameras' ``regular/{side}_video.mp4`` writers (mp4v at the session's rate and size)."""
    fourcc = cv2.VideoWriter_fourcc(*"mp4v")
    writers = {s: cv2.VideoWriter(str(folder / "regular" / f"{s}_video.mp4"), fourcc, session.fps, session.size)
               for s in SIDES}
    for s, w in writers.items():
        if not w.isOpened():
            raise SurgcalibError(f"{folder / 'regular' / f'{s}_video.mp4'}: OpenCV cannot open an mp4v video writer")
    return writers


@dataclass
class Views:
    """What rendering and labelling one video's frames needs (see :meth:`render`)."""

    session: Session
    video: int
    truth: dict[str, VideoTruth]
    tracks: dict[str, dict[str, np.ndarray]]  # side -> arm -> [N, 7, 2] true distorted pixels
    images: bool
    banks: list | None
    grey: np.ndarray

    @classmethod
    def of(cls, session: Session, video: int, frames: int, truth: dict[str, VideoTruth], images: bool) -> Views:
        rng = np.random.default_rng(np.random.SeedSequence([session.seed, 2, video]))
        W, H = session.size
        tracks = {side: {a: session.rig.project(truth[a].keypoints.reshape(-1, 3), side).reshape(frames, 7, 2)
                         for a in session.arms} for side in SIDES}
        banks = [noise_bank((W, H), rng) for _ in range(2)] if images else None
        return cls(session, video, truth, tracks, images, banks, np.full((H, W, 3), 128, np.uint8))

    def render(self, n: int, si: int):
        """Image, mask, visibility and labels of frame ``n`` in camera ``si`` (own random streams for
        the image and for the labels, so the labels do not depend on whether images are made)."""
        session, truth, side = self.session, self.truth, SIDES[si]
        arms = list(session.arms)
        exposure = 0.5 * session.fps / FPS  # a 1/60 s exposure, in frame intervals
        states = [ArmState(label=session.arms[a].label, parts=truth[a].parts[n], keypoints=truth[a].keypoints[n],
                           shaft_length=float(truth[a].shaft_len[n]),
                           image_motion={side: image_motion(self.tracks[side][a][:, 2], n, exposure)},
                           geometry=session.world.geometry) for a in arms]
        img = mask = None
        scene = session.scene
        if self.images:
            r = np.random.default_rng(np.random.SeedSequence([session.seed, 3, self.video, n, si]))
            view = scene.render(states, side)
            img = finish(view, scene.grids[side], states, side, session.imperfections, r, session.size[0] / 640.0,
                         self.banks[si])
            mask = view.mask
        vis = {a: scene.visible(states, i, side, OCCLUSION_TOL) for i, a in enumerate(arms)}
        r_lab = np.random.default_rng(np.random.SeedSequence([session.seed, 4, self.video, n, si]))
        order = label_order(session, truth, self.video, n, si)
        lab = label_frame({a: self.tracks[side][a][n][order[a]] for a in arms}, {a: vis[a][order[a]] for a in arms},
                          session.size, n, session.labels, r_lab)
        return img, mask, vis, lab, order


@dataclass
class Found:
    """What the frames of one video gave, per camera side: labels, boxes, visibility and what was swapped."""

    keypoints: dict[str, dict]
    boxes: dict[str, dict]
    visible: dict[str, np.ndarray]
    swapped: dict[str, list]
    dot_ids: dict[str, list]

    @classmethod
    def empty(cls, arms: list[str], frames: int) -> Found:
        return cls({s: {} for s in SIDES}, {s: {} for s in SIDES}, {a: np.zeros((frames, 2, 7), bool) for a in arms},
                   {s: [] for s in SIDES}, {s: [] for s in SIDES})

    def add(self, session: Session, n: int, si: int, mask, vis, lab, order) -> None:
        """Frame ``n`` of camera ``si``: its labels, its boxes (when rendered) and what the labeller did."""
        side, arms = SIDES[si], list(session.arms)
        if mask is not None:
            self.boxes[side][str(n)] = {f"obj{i + 1}": bbox(mask, session.arms[a].label) for i, a in enumerate(arms)}
        for a in arms:
            self.visible[a][n, si] = vis[a]
        self.keypoints[side][n] = lab.points
        if lab.swapped:
            self.swapped[side].append({"frame": n, "arms": lab.swapped})
        for a in arms:
            pairs = [p for p, (i, _) in DOT_PAIRS.items() if order[a][i] != i]
            if pairs:
                self.dot_ids[side].append({"frame": n, "arm": a, "pairs": pairs})

    def labels(self, images: bool) -> VideoLabels:
        return VideoLabels(self.keypoints, self.boxes if images else None, self.visible, self.swapped, self.dot_ids)
