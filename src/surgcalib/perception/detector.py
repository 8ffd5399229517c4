"""The detector: a loaded perception model run on RGB frames of any size, with the jaw-tip refiner.

:class:`Detector` resizes frames to the main network's input, decodes its keypoints and masks at the
frames' size and, with a tip refiner in the model file, replaces each arm's two tips by the refiner's
(:mod:`~surgcalib.perception.refine`). The two tips of an arm come from one two-peak heatmap, so which
is "left" (id 4/11) and which "right" (5/12) is not known from one frame: :meth:`Detector.run` keeps the
order that moves the tips least from the previous frame, so the ids follow each jaw through a video.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator

import cv2
import numpy as np
import torch

from surgcalib.perception.decode import arm_probabilities, decode_keypoints, decode_masks
from surgcalib.perception.layout import TIP_SLOTS, classes_to_mask_values, rescale_points
from surgcalib.perception.model import ModelFile
from surgcalib.perception.prior import TipPeaks
from surgcalib.perception.refine import refine_frame_tips

#: an arm whose main-network tips are both less confident than this is taken to be out of view, and its
#: tips are not refined (the refiner would look for them in a window placed at random)
REFINE_MIN_CONFIDENCE = 0.1


@dataclass
class FrameDetection:
    """Detections of one frame, at that frame's own image size."""

    frame: int
    uv: np.ndarray  # [K, 2] pixels, K = len(DETECTED_IDS) (never NaN: see confidence)
    confidence: np.ndarray  # [K]
    mask: np.ndarray  # uint8 [H, W] values 0/1/3
    peaks: TipPeaks | None = None  # the tip refiner's peaks per arm (frame px), None without a refiner


class Detector:
    """A loaded model ready to run on RGB frames of any size.

    Args:
        model_file: from :func:`~surgcalib.perception.model.load_model`.
        threads: torch CPU threads.
        device: torch device (``"cpu"`` or a CUDA device where there is one).
        refine: use the model file's tip refiner, where it has one.
        mirror_tips: the refiner also looks at each window mirrored left-right and averages the two
            (:func:`~surgcalib.perception.refine.refiner_outputs`; twice its cost).
    """

    def __init__(self, model_file: ModelFile, threads: int | None = None, device: str | torch.device = "cpu",
                 refine: bool = True, mirror_tips: bool = True):
        self.model = model_file.model.to(device).eval()
        self.config = model_file.config
        self.device = torch.device(device)
        self.refiner = model_file.refiner.to(device).eval() if (refine and model_file.refiner is not None) else None
        self.mirror_tips = bool(mirror_tips)
        if threads:
            torch.set_num_threads(int(threads))

    @torch.no_grad()
    def predict(self, images: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, TipPeaks | None]]:
        """Run on a batch of frames.

        Args:
            images: ``uint8 [H, W, 3]`` RGB frames (all of one size).

        Returns:
            Per frame ``(uv [K, 2], confidence [K], mask values uint8 [H, W], the tip refiner's peaks per arm
            or None without a refiner)`` at the frames' size.
        """
        w_in, h_in = self.config.input_size
        h, w = images[0].shape[:2]
        x = np.stack([cv2.resize(im, (w_in, h_in), interpolation=cv2.INTER_AREA) if (im.shape[1], im.shape[0]) !=
                      (w_in, h_in) else im for im in images])
        xt = torch.from_numpy(x).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        out = self.model(xt)
        kp = decode_keypoints(out.heatmap, out.offset, self.config.head_stride)
        uv = rescale_points(kp.uv.cpu().numpy().astype(np.float64), (w_in, h_in), (w, h))
        conf = kp.confidence.cpu().numpy()
        peaks: list[TipPeaks | None] = [None] * len(images)
        if self.refiner is not None:
            arm_prob = arm_probabilities(out.mask).cpu().numpy() if self.refiner.config.arm_mask else None
            for i, im in enumerate(images):
                peaks[i] = self._refine(im, uv[i], conf[i], None if arm_prob is None else arm_prob[i])
        classes = decode_masks(out.mask, (w, h)).cpu().numpy()
        return [(uv[i], conf[i], classes_to_mask_values(classes[i]), peaks[i]) for i in range(len(images))]

    def _refine(self, image: np.ndarray, uv: np.ndarray, conf: np.ndarray, arm_prob: np.ndarray | None) -> TipPeaks:
        """Replace, in place, the tips ``uv [K, 2]`` / ``conf [K]`` of one frame by the refiner's
        (``arm_prob [A, h, w]``: per arm its mask probability at the input size, for a refiner that takes it)
        and return its peaks (NaN for the arms out of view)."""
        seen = TipPeaks.empty(len(TIP_SLOTS))
        arms = np.flatnonzero(conf[TIP_SLOTS].max(1) >= REFINE_MIN_CONFIDENCE)  # the arms in view
        if len(arms):
            slots = TIP_SLOTS[arms]
            uv[slots], conf[slots], got = refine_frame_tips(
                self.refiner, image, uv[slots], self.config.input_size,
                arm_masks=None if arm_prob is None else arm_prob[arms], confidence=conf[slots],
                mirror=self.mirror_tips, device=self.device)
            seen.own[arms], seen.candidates[arms] = got.own, got.candidates
        return seen

    def run(self, frames: Iterable[tuple[int, np.ndarray]], batch_size: int = 4) -> Iterator[FrameDetection]:
        """Detect on ``(n, frame)`` pairs (e.g. ``Recording.iter_frames``), in order, with tip ids kept
        consistent from frame to frame."""
        prev: np.ndarray | None = None
        buf: list[tuple[int, np.ndarray]] = []

        def flush() -> Iterator[FrameDetection]:
            nonlocal prev
            for (n, _), (uv, conf, mask, peaks) in zip(buf, self.predict([f for _, f in buf])):
                if prev is not None:
                    for i, j in TIP_SLOTS:
                        keep = np.linalg.norm(uv[i] - prev[i]) + np.linalg.norm(uv[j] - prev[j])
                        swap = np.linalg.norm(uv[j] - prev[i]) + np.linalg.norm(uv[i] - prev[j])
                        if swap < keep:
                            uv[[i, j]], conf[[i, j]] = uv[[j, i]], conf[[j, i]]
                prev = uv.copy()
                yield FrameDetection(n, uv, conf, mask, peaks)
            buf.clear()

        for item in frames:
            buf.append(item)
            if len(buf) == batch_size:
                yield from flush()
        if buf:
            yield from flush()
