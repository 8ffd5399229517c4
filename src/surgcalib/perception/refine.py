"""Inference of the jaw-tip refiner: each arm's tips looked for again in a zoomed window about its jaws.

The main network finds the tips on a stride-2 grid of a 320x256 view of the frame, where a jaw is a
few pixels wide and its apex is blurred into the tissue. The refiner (:class:`~surgcalib.perception.tipnet.TipRefiner`)
looks again, per arm, at a ``crop_size`` x ``crop_size`` window sampled at ``zoom`` times the main
network's resolution (:mod:`~surgcalib.perception.window`), centred on the midpoint of the main
network's two tips, and predicts that arm's two tips there (one two-peak heatmap on a stride-1 grid plus
sub-pixel offsets, the same targets and losses as the main network). With ``arm_mask`` the window has a
fourth channel, the main network's mask probability for that arm, which tells the refiner which
instrument's tips to find when both are in the window. Its tips and their confidences replace the main
network's (:mod:`~surgcalib.perception.detector`).

The refiner can also look at each window mirrored left-right (its one tip channel has no handedness) and
average the two heatmaps (:func:`refiner_outputs`). Where it sees one tip but the main network saw two
well apart (one jaw faint or half hidden), the second tip is its strongest local maximum near the main
network's far tip, or that tip itself (:func:`refine_tips`). Where both tips are still on one peak, the
jaws are closed or their ends have merged into one blob, whose elongation says how far apart they are
(:func:`split_merged`). :func:`refine_tips` also returns the refiner's strongest peaks, from which a
calibration's kinematic prior can choose again (:mod:`~surgcalib.perception.prior`).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from surgcalib.errors import ConfigError
from surgcalib.perception.decode import OFFSET_LIMIT, decode_keypoints, local_maxima
from surgcalib.perception.layout import rescale_points
from surgcalib.perception.prior import TipPeaks, peak_candidates
from surgcalib.perception.tipnet import TipRefiner
from surgcalib.perception.window import (
    apply_affine,
    crop,
    frame_scale,
    frame_size,
    invert_affine,
    mask_window,
    window_affine,
)

#: the refiner's one heatmap channel holds an arm's two tips
REFINE_CHANNELS: tuple[tuple[int, ...], ...] = ((1, 2),)
#: a blob of the refiner's heatmap that holds both tips is measured within this radius (window px: two
#: stds of its training targets, ``RefineTrainConfig.heatmap_sigma``) and above this share of its peak
#: (:func:`split_merged`)
MERGED_RADIUS = 6
MERGED_LEVEL = 0.5
#: a second tip is looked for near the main network's when its two tips are this far apart (window px) ...
GUIDE_MIN_SEPARATION = 10.0
#: ... within this distance of the main network's tip (window px) ...
GUIDE_RADIUS = 8.0
#: ... at a local maximum of at least this probability
GUIDE_MIN_PROBABILITY = 0.05


def _windows(net: TipRefiner, image: np.ndarray, tips: np.ndarray, base_scale: float,
             arm_masks: np.ndarray | None) -> tuple[list[np.ndarray], np.ndarray]:
    """Per arm the upright window's affine about its tips' midpoint, and the windows ``uint8 [A, S, S, C]``
    (RGB, and the arm's mask with ``net.config.arm_mask``)."""
    S = net.config.crop_size
    As = [window_affine(mid, base_scale, 0.0, S) for mid in np.asarray(tips, dtype=np.float64).mean(1)]
    wins = np.stack([crop(image, A, S) for A in As])
    if net.config.arm_mask:
        if arm_masks is None:
            raise ConfigError("this tip refiner takes the arm's mask as an input: pass arm_masks")
        masks = np.stack([mask_window(arm_masks[a], A, net.config.zoom, S, net.config.mask_blur)[..., None]
                          for a, A in enumerate(As)])  # [A, S, S, 1]
        wins = np.concatenate([wins, masks], -1)
    return As, wins


def _guide_second_tips(out: np.ndarray, conf: np.ndarray, uv: np.ndarray, tips: np.ndarray, confidence: np.ndarray,
                       As: list[np.ndarray], prob: np.ndarray, peaks: np.ndarray, off: np.ndarray,
                       second_peak: float) -> None:
    """In place, per arm the refiner saw one tip of (``uv [A, 2, 2]`` window px on one point) while the main
    network has both ``tips`` above ``second_peak`` and well apart: its second tip ``out`` (frame px) and
    ``conf``, the refiner's local maximum near the main network's far tip, or that tip itself."""
    for a, A in enumerate(As):
        if np.linalg.norm(uv[a, 0] - uv[a, 1]) > 1e-9 or not (np.asarray(confidence[a]) >= second_peak).all():
            continue
        main = apply_affine(A, np.asarray(tips[a], dtype=np.float64))
        far = int(np.argmax(np.linalg.norm(main - uv[a, 0], axis=1)))
        if np.linalg.norm(main[0] - main[1]) < GUIDE_MIN_SEPARATION \
                or np.linalg.norm(main[far] - uv[a, 0]) < GUIDE_MIN_SEPARATION:
            continue
        near = _local_max_near(prob[a], peaks[a], off[a], main[far])
        out[a, 1] = tips[a][far] if near is None else apply_affine(invert_affine(A), near)
        conf[a, 1] = confidence[a][far]


@torch.no_grad()
def refine_tips(net: TipRefiner, image: np.ndarray, tips: np.ndarray, base_scale: float,
                arm_masks: np.ndarray | None = None, confidence: np.ndarray | None = None,
                second_peak: float = 0.3, mirror: bool = False,
                device: str | torch.device = "cpu") -> tuple[np.ndarray, np.ndarray, TipPeaks]:
    """Look for each arm's tips again in a window centred on the midpoint of its first estimates.

    Args:
        net: the refiner (eval mode).
        image: ``uint8 [H, W, 3]`` RGB frame at the refiner's frame size.
        tips: ``[A, 2, 2]`` per arm the two tips (frame px) from the main network.
        base_scale: window px per frame px (:func:`~surgcalib.perception.window.frame_scale`).
        arm_masks: ``[A, h, w]`` per arm its mask probability at the main network's input size (needed
            when the refiner has an arm-mask input).
        confidence: ``[A, 2]`` the main network's confidences of ``tips``; with them, an arm the refiner
            sees one tip of while the main network has both above ``second_peak`` and
            ``GUIDE_MIN_SEPARATION`` apart gets its second tip near the main network's far tip.
        second_peak: as in :func:`~surgcalib.perception.decode.decode_keypoints`.
        mirror: also look at each window mirrored left-right and average (:func:`refiner_outputs`).

    Returns:
        (tips ``[A, 2, 2]`` frame px, confidence ``[A, 2]``, the refiner's peaks in frame px for a kinematic
        prior to choose from, :mod:`~surgcalib.perception.prior`), the two tips of an arm ordered by
        confidence (a second tip taken from the main network last).
    """
    As, wins = _windows(net, image, tips, base_scale, arm_masks)
    x = torch.from_numpy(wins).to(device)
    heat, off = refiner_outputs(net, x.permute(0, 3, 1, 2).float().div_(255.0), mirror)
    kp = decode_keypoints(heat, off, 1, second_peak=second_peak, channels=REFINE_CHANNELS)
    uv = kp.uv.cpu().numpy().astype(np.float64)
    conf = kp.confidence.cpu().numpy().astype(np.float64)
    back = [invert_affine(A) for A in As]
    out = np.stack([apply_affine(B, uv[a]) for a, B in enumerate(back)])
    prob = heat[:, 0].sigmoid()
    peaks = local_maxima(prob[:, None])[:, 0].cpu().numpy()
    prob, off = prob.cpu().numpy(), off[:, 0].clamp(-OFFSET_LIMIT, OFFSET_LIMIT).cpu().numpy()
    cand = np.stack([peak_candidates(prob[a], peaks[a], off[a]) for a in range(len(As))])
    cand[..., :2] = np.stack([apply_affine(B, cand[a, :, :2]) for a, B in enumerate(back)])
    seen = TipPeaks(out.copy(), cand)
    if confidence is not None:
        _guide_second_tips(out, conf, uv, tips, confidence, As, prob, peaks, off, second_peak)
    for a in range(len(As)):  # both tips still on one peak: split it by its shape
        if np.linalg.norm(out[a, 0] - out[a, 1]) < 1e-9:
            out[a] = apply_affine(back[a], split_merged(prob[a], uv[a, 0]))
    return out, conf, seen


def refiner_outputs(net: TipRefiner, windows: torch.Tensor, mirror: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The refiner's (heatmap logits ``[B, 1, S, S]``, offsets ``[B, 1, 2, S, S]``) for ``windows``
    ``[B, C, S, S]``; with ``mirror``, the mean of those and of the left-right mirrored windows' outputs
    mirrored back (x offsets negated), which is exactly mirror-equivariant."""
    if not mirror:
        return net(windows)
    n = windows.shape[0]
    heat, off = net(torch.cat([windows, windows.flip(-1)]))
    back = off[n:].flip(-1)
    back = torch.stack([-back[:, :, 0], back[:, :, 1]], 2)
    return (heat[:n] + heat[n:].flip(-1)) / 2, (off[:n] + back) / 2


def split_merged(prob: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The two tips ``[2, 2]`` (window px) of one blob of a stride-1 heatmap ``prob [S, S]`` that holds both,
    either side of its peak ``centre [2]``.

    Two blobs of one std at ``±d/2`` make one whose variance along their axis exceeds the variance
    across it by ``d²/4``. So the tips are put at ``centre ∓ sqrt(λ1 - λ2) e1``, where ``λ1 >= λ2``
    and ``e1`` are the eigenvalues and major axis of the blob's second moments (its pixels within
    :data:`MERGED_RADIUS` of the peak and above :data:`MERGED_LEVEL` of its value). A round blob
    (closed jaws) leaves both at the peak.
    """
    centre = np.asarray(centre, np.float64)
    S = prob.shape[0]
    x0, y0 = np.clip(np.round(centre).astype(int), 0, S - 1)
    ys, xs = np.mgrid[max(0, y0 - MERGED_RADIUS):min(S, y0 + MERGED_RADIUS + 1),
                      max(0, x0 - MERGED_RADIUS):min(S, x0 + MERGED_RADIUS + 1)]
    w = prob[ys, xs].astype(np.float64)
    w = np.where(w >= MERGED_LEVEL * prob[y0, x0], w, 0.0)
    if not w.sum() > 0:
        return np.stack([centre, centre])
    d = np.stack([xs - (w * xs).sum() / w.sum(), ys - (w * ys).sum() / w.sum()])  # [2, h, w]
    lam, vec = np.linalg.eigh(np.einsum("ihw,jhw,hw->ij", d, d, w) / w.sum())
    half = np.sqrt(max(lam[1] - lam[0], 0.0)) * vec[:, 1]
    return np.stack([centre - half, centre + half])


def _local_max_near(prob: np.ndarray, peaks: np.ndarray, off: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """The strongest local maximum of a stride-1 heatmap ``prob [S, S]`` within ``GUIDE_RADIUS`` of ``uv``
    and of at least ``GUIDE_MIN_PROBABILITY``, with its offset ``off [2, S, S]`` (window px), or None."""
    ys, xs = np.nonzero(peaks & (prob >= GUIDE_MIN_PROBABILITY))
    near = np.hypot(xs - uv[0], ys - uv[1]) < GUIDE_RADIUS
    if not near.any():
        return None
    k = np.argmax(np.where(near, prob[ys, xs], -1.0))
    y, x = ys[k], xs[k]
    return np.array([x + off[0, y, x], y + off[1, y, x]], dtype=np.float64)


def refine_frame_tips(net: TipRefiner, image: np.ndarray, tips: np.ndarray, input_size: tuple[int, int],
                      arm_masks: np.ndarray | None = None, confidence: np.ndarray | None = None,
                      second_peak: float = 0.3, mirror: bool = False,
                      device: str | torch.device = "cpu") -> tuple[np.ndarray, np.ndarray, TipPeaks]:
    """:func:`refine_tips` on a frame of any size: the frame is resized to the refiner's frame size
    (:func:`~surgcalib.perception.window.frame_size`, when it differs) and the tips are mapped there and back.

    Args:
        image: ``uint8 [H, W, 3]`` RGB frame.
        tips: ``[A, 2, 2]`` per arm the two tips, in ``image``'s pixels.
        input_size: the main network's input (W, H).
        arm_masks, confidence, second_peak, mirror: as in :func:`refine_tips` (masks at ``input_size``).

    Returns:
        (tips ``[A, 2, 2]``, confidence ``[A, 2]``, the refiner's peaks), in ``image``'s pixels.
    """
    size = frame_size(net.config, input_size)
    h, w = image.shape[:2]
    big = image if (w, h) == size else cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    uv, conf, seen = refine_tips(net, big, rescale_points(np.asarray(tips, dtype=np.float64), (w, h), size),
                                 frame_scale(net.config, input_size[0], size[0]), arm_masks=arm_masks,
                                 confidence=confidence, second_peak=second_peak, mirror=mirror, device=device)

    def to_image(q: np.ndarray) -> np.ndarray:
        return rescale_points(q, size, (w, h))

    return to_image(uv), conf, seen.mapped(to_image)
