"""SAM 2 adapter: instrument masks from keypoint prompts, propagated through a video.

For users who have SAM 2 (``pip install 'surgcalib[sam2]'`` on a machine where torch and torchvision
builds match, and a checkpoint such as ``sam2.1_hiera_large.pt``). ``sam2`` is imported only inside
:func:`~surgcalib.perception.sam2_build.build_sam2_predictor` and its helpers; everything here talks to
any object with the ``SAM2VideoPredictor`` interface (``init_state``, ``add_new_points_or_box``, ``propagate_in_video``).
The project's tests use a stand-in with that interface; ``benchmarks/sam2_check.py`` runs the real
SAM 2 code (a model built from its packaged config, random weights) where ``sam2`` is installed.

Procedure (:func:`segment_video`):

1. Frames are written as ``{k:05d}.jpg`` (k = 0.. within the session) into a temporary folder (SAM 2's
   video loader reads a JPEG folder sorted by the integer stem). A session is the whole video, or
   ``chunk`` frames of it: SAM 2 keeps every frame of a session in memory at 1024 x 1024.
2. Prompts (:func:`build_prompts`): on each prompt frame, one SAM 2 object per arm (object id = arm
   number, 1 or 3) with the arm's labelled/detected keypoints as positive clicks, one extra positive
   click further up the shaft (the shaft dot -> away from the jaw pivot, kept only inside the image),
   and the other arm's keypoints as negative clicks so that crossing instruments stay apart.
   Prompt frames: the first frame after the session's first where an arm has at least ``min_points``
   points (the first frame's labels can be inaccurate in SurgPose), plus every ``every`` frames if asked;
   an arm that never has ``min_points`` is prompted where it has the most (at least one).
3. Propagation forwards from the first prompt frame, then backwards from it when it is not frame 0.
4. Post-processing (:func:`masks_from_logits`): each pixel goes to the arm with the largest positive
   logit; components smaller than ``min_area`` pixels are removed; written as ``masks_left/frame{N}.png``.
"""

from __future__ import annotations

import itertools
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from surgcalib.arms import ARM_NUMBERS
from surgcalib.errors import ConfigError, SurgcalibError
from surgcalib.io import atomic_write_json
from surgcalib.kinematics.keypoints import KEYPOINT_IDS
from surgcalib.perception.io import write_mask
from surgcalib.perception.sam2_build import (
    build_sam2_predictor,
    packaged_configs,
    resolve_model_cfg,
)

__all__ = ["ARM_NUMBERS", "Prompt", "SegmentResult", "build_prompts", "build_sam2_predictor", "masks_from_logits",
           "packaged_configs", "resolve_model_cfg", "segment_video"]

#: SAM 2's object id of an arm is its number (:data:`ARM_NUMBERS`), also its value in a ``masks_left/`` mask.


@dataclass
class Prompt:
    """Clicks for one SAM 2 object on one frame (pixels of the frames given to SAM 2)."""

    frame: int
    arm: str
    obj_id: int
    points: np.ndarray  # [P, 2] float32 (x, y)
    labels: np.ndarray  # [P] int32, 1 positive, 0 negative


def _inside(p: np.ndarray, size: tuple[int, int]) -> bool:
    return bool(np.isfinite(p).all() and 0 <= p[0] <= size[0] - 1 and 0 <= p[1] <= size[1] - 1)


def build_prompts(keypoints: np.ndarray, size: tuple[int, int], arms: Iterable[str] = ("PSM1", "PSM3"),
                  frames: Iterable[int] | None = None, every: int = 0, min_points: int = 3,
                  negatives: bool = True, shaft_point: bool = True) -> list[Prompt]:
    """Point prompts per arm from keypoints (labels or detections).

    Args:
        keypoints: ``[N, 14, 2]`` pixels at the size of the frames SAM 2 sees, NaN = missing.
        size: those frames' (W, H).
        arms: arms to segment.
        frames: explicit prompt frames; default: the first frame >= 1 where the arm has ``min_points``
            points (frame 0 only if no other qualifies), plus every ``every``-th frame after it. An arm
            with ``min_points`` on no frame is prompted on the frames where it has the most points (if
            any): an instrument whose tips are hidden or out of view still gets a mask.
        every: re-prompt period in frames (0 = once).
        min_points: keypoints of an arm that make a frame a good prompt frame.
        negatives: add the other arms' keypoints as negative clicks.
        shaft_point: add a positive click up the shaft (shaft dot + 1.5 x (shaft dot - jaw pivot)).

    Returns:
        Prompts sorted by frame then arm. An arm with no qualifying frame gets none.

    Raises:
        ConfigError: an unknown arm.
    """
    arms = list(arms)
    for a in arms:
        if a not in ARM_NUMBERS:
            raise ConfigError(f"SAM 2 prompts: unknown arm {a!r}; expected one of {sorted(ARM_NUMBERS)}")
    kp = np.asarray(keypoints, dtype=np.float64)
    out: list[Prompt] = []
    for arm in arms:
        idx = np.asarray(KEYPOINT_IDS[arm]) - 1
        count = np.isfinite(kp[:, idx]).all(-1).sum(1)  # [N]: the arm's points per frame
        for f in _prompt_frames(count, frames, every, min_points):
            out.append(_frame_prompt(kp[f], f, arm, arms, size, negatives, shaft_point))
    out.sort(key=lambda p: (p.frame, p.obj_id))
    return out


def _prompt_frames(count: np.ndarray, frames: Iterable[int] | None, every: int, min_points: int) -> list[int]:
    """An arm's prompt frames from its point count per frame (the rules of :func:`build_prompts`)."""
    if frames is not None:
        return [int(f) for f in frames if 0 <= int(f) < len(count) and count[int(f)] > 0]
    good = np.flatnonzero(count >= min(min_points, max(int(count.max(initial=0)), 1)))
    later = good[good >= 1]
    first = int(later[0]) if len(later) else (int(good[0]) if len(good) else None)
    if first is None:
        return []
    chosen = [first]
    if every > 0:
        chosen += [int(f) for f in good if f > first and (f - first) % every == 0]
    return chosen


def _frame_prompt(kp: np.ndarray, f: int, arm: str, arms: list[str], size: tuple[int, int], negatives: bool,
                  shaft_point: bool) -> Prompt:
    """The clicks for ``arm`` on frame ``f`` from that frame's keypoints ``kp [14, 2]``: its own points, the
    point up the shaft and the other arms' points as negatives."""
    idx = np.asarray(KEYPOINT_IDS[arm]) - 1
    pos = [kp[i] for i in idx if np.isfinite(kp[i]).all()]
    shaft, pivot = kp[idx[0]], kp[idx[2]]
    if shaft_point and np.isfinite(shaft).all() and np.isfinite(pivot).all():
        extra = shaft + 1.5 * (shaft - pivot)
        if _inside(extra, size):
            pos.append(extra)
    neg = []
    if negatives:
        for other in arms:
            if other != arm:
                neg += [kp[i - 1] for i in KEYPOINT_IDS[other] if np.isfinite(kp[i - 1]).all()]
    pts = np.asarray(pos + neg, dtype=np.float32).reshape(-1, 2)
    labels = np.asarray([1] * len(pos) + [0] * len(neg), dtype=np.int32)
    return Prompt(f, arm, ARM_NUMBERS[arm], pts, labels)


def masks_from_logits(logits: np.ndarray, obj_ids: list[int], min_area: int = 50) -> np.ndarray:
    """SAM 2 per-object logits of one frame -> a ``masks_left/`` mask.

    Args:
        logits: ``[n_obj, H, W]`` (or ``[n_obj, 1, H, W]``) mask logits; > 0 is inside.
        obj_ids: object id (= arm number) of each row.
        min_area: connected components smaller than this (pixels) are dropped.

    Returns:
        ``uint8 [H, W]``: 0 background, else the arm number of the pixel's most confident object.
    """
    lg = np.asarray(logits, dtype=np.float32)
    if lg.ndim == 4:
        lg = lg[:, 0]
    h, w = lg.shape[-2:]
    out = np.zeros((h, w), np.uint8)
    if lg.shape[0] == 0:
        return out
    best = lg.argmax(0)
    inside = lg.max(0) > 0
    for k, oid in enumerate(obj_ids):
        m = (inside & (best == k)).astype(np.uint8)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        for c in range(1, n):
            if stats[c, cv2.CC_STAT_AREA] >= min_area:
                out[lab == c] = oid
    return out


@dataclass
class SegmentResult:
    """What :func:`segment_video` wrote."""

    masks_dir: Path
    n_frames: int
    prompts: list[Prompt]
    area_fraction: dict[str, float] = field(default_factory=dict)
    """Mean fraction of the image each arm covers."""
    empty_frames: dict[str, int] = field(default_factory=dict)
    """Frames where an arm has no mask at all."""


def _write_jpeg_folder(frames: Iterable[tuple[int, np.ndarray]], folder: Path, progress: bool,
                       first: int = 0) -> tuple[int, tuple[int, int]]:
    n, size = 0, (0, 0)
    for k, (i, img) in enumerate(tqdm(frames, desc="frames for SAM 2", disable=not progress)):
        if i != first + k:
            raise SurgcalibError(f"SAM 2 needs the frames in order from 0; got frame {i} at position {first + k}")
        cv2.imwrite(str(folder / f"{k:05d}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        n, size = k + 1, (img.shape[1], img.shape[0])
    return n, size


def _logits_numpy(logits: Any) -> np.ndarray:
    # SAM 2 yields float32 torch tensors on the model's device (made under inference_mode); a stand-in may
    # yield numpy arrays.
    return logits.detach().float().cpu().numpy() if hasattr(logits, "detach") else np.asarray(logits, np.float32)


def _run_session(predictor: Any, folder: str, n: int, prompts: list[Prompt], offload_video_to_cpu: bool,
                 ) -> Iterator[tuple[int, list[int], np.ndarray]]:
    """One SAM 2 inference session over a JPEG folder of ``n`` frames: yields ``(local frame, obj_ids,
    logits [n_obj, 1, H, W])`` once per frame, forwards from the first prompt frame, then backwards."""
    state = predictor.init_state(video_path=folder, offload_video_to_cpu=offload_video_to_cpu)
    for p in prompts:
        predictor.add_new_points_or_box(inference_state=state, frame_idx=p.frame, obj_id=p.obj_id,
                                        points=p.points, labels=p.labels)
    start = min(p.frame for p in prompts)
    seen: set[int] = set()
    # SAM 2 yields nothing for a backward pass from frame 0, so that pass is only asked for when needed.
    for reverse in [False] + ([True] if start > 0 else []):
        for f, obj_ids, logits in predictor.propagate_in_video(state, start_frame_idx=start, reverse=reverse):
            f = int(f)
            if f in seen:
                continue
            seen.add(f)
            yield f, [int(o) for o in obj_ids], _logits_numpy(logits)
    missing = sorted(set(range(n)) - seen)
    if missing:
        raise SurgcalibError(f"SAM 2 returned no masks for {len(missing)} frames (first {missing[:5]})")


def segment_video(predictor: Any, frames: Iterable[tuple[int, np.ndarray]], keypoints: np.ndarray, out_dir: str | Path,
                  arms: Iterable[str] = ("PSM1", "PSM3"), every: int = 0, min_area: int = 50,
                  offload_video_to_cpu: bool = True, work_dir: str | Path | None = None,
                  progress: bool = True, chunk: int = 0) -> SegmentResult:
    """Segment the instruments of one video with SAM 2 and write ``out_dir/masks_left/``.

    Args:
        predictor: a ``SAM2VideoPredictor`` (see :func:`build_sam2_predictor`) or an object with its
            interface.
        frames: ``(n, RGB frame)`` for n = 0..N-1 in order (e.g. ``Recording.iter_frames()`` at the raw size).
        keypoints: ``[N, 14, 2]`` prompts' source at the frames' size (labels or detections), NaN missing.
        out_dir: output folder; masks go to ``out_dir/masks_left/frame{N}.png``, a summary to
            ``out_dir/segment.json``.
        arms, every: see :func:`build_prompts` (applied within each chunk).
        min_area: see :func:`masks_from_logits`.
        offload_video_to_cpu: keep SAM 2's frame tensors in CPU memory rather than on the GPU.
        work_dir: where the temporary JPEG folder goes (default: the system temp folder).
        chunk: frames per SAM 2 session (0 = the whole video in one). SAM 2 holds every frame of a
            session as a float32 ``3 x 1024 x 1024`` tensor (12.6 MB a frame, 12.6 GB for 1000 frames),
            so long videos are cut into sessions of ``chunk`` frames, each prompted afresh from its own
            keypoints; a chunk where no arm has a prompt gets empty masks.

    Returns:
        :class:`SegmentResult`.

    Raises:
        SurgcalibError: no arm has a usable prompt anywhere, the frames are out of order, or SAM 2
            skipped frames.
    """
    out_dir = Path(out_dir)
    masks_dir = out_dir / "masks_left"
    arms = list(arms)
    if chunk < 0:
        raise ConfigError(f"SAM 2 segmentation: chunk must be >= 0 frames, got {chunk}")
    it = iter(frames)
    area, empty = dict.fromkeys(arms, 0.0), dict.fromkeys(arms, 0)
    all_prompts: list[Prompt] = []
    n_frames, size, first = 0, (0, 0), 0
    while True:
        with tempfile.TemporaryDirectory(prefix="surgcalib_sam2_", dir=work_dir) as tmp:
            n, sz = _write_jpeg_folder(itertools.islice(it, chunk) if chunk else it, Path(tmp), progress, first)
            if n == 0:
                break
            size = sz
            prompts = build_prompts(keypoints[first:first + n], size, arms, every=every)
            if not prompts and not chunk:
                raise SurgcalibError("SAM 2 segmentation: no frame has enough keypoints of any arm to prompt from")
            results = _chunk_results(predictor, tmp, n, size, prompts, offload_video_to_cpu)
            _write_masks(results, masks_dir, first, min_area, area, empty)
            all_prompts += [Prompt(p.frame + first, p.arm, p.obj_id, p.points, p.labels) for p in prompts]
        first += n
        n_frames = first
        if not chunk or n < chunk:
            break
    _check_segmented(n_frames, all_prompts)
    res = SegmentResult(masks_dir, n_frames, all_prompts, {a: area[a] / n_frames for a in arms}, empty)
    _write_summary(out_dir, res, size, arms, min_area, chunk)
    return res


def _check_segmented(n_frames: int, prompts: list[Prompt]) -> None:
    """Refuse a video without frames, or one where no chunk had a prompt."""
    if n_frames == 0:
        raise SurgcalibError("SAM 2 segmentation: the video has no frames")
    if not prompts:
        raise SurgcalibError("SAM 2 segmentation: no frame has enough keypoints of any arm to prompt from")


def _chunk_results(predictor: Any, folder: str, n: int, size: tuple[int, int], prompts: list[Prompt],
                   offload_video_to_cpu: bool) -> Iterable[tuple[int, list[int], np.ndarray]]:
    """A chunk's per-frame ``(frame, obj_ids, logits)``: SAM 2's, or no object on any frame without prompts."""
    if prompts:
        return _run_session(predictor, folder, n, prompts, offload_video_to_cpu)
    return ((f, [], np.zeros((0, 1, size[1], size[0]), np.float32)) for f in range(n))


def _write_masks(results: Iterable[tuple[int, list[int], np.ndarray]], masks_dir: Path, first: int, min_area: int,
                 area: dict[str, float], empty: dict[str, int]) -> None:
    """Write one session's masks (its frame ``f`` as ``first + f``), adding per arm (the keys of ``area``)
    its share of each frame to ``area`` and the frames without it to ``empty``."""
    for f, obj_ids, lg in results:
        mask = masks_from_logits(lg, obj_ids, min_area)
        write_mask(masks_dir, first + f, mask)
        for a in area:
            frac = float((mask == ARM_NUMBERS[a]).mean())
            area[a] += frac
            empty[a] += frac == 0.0


def _write_summary(out_dir: Path, res: SegmentResult, size: tuple[int, int], arms: list[str], min_area: int,
                   chunk: int) -> None:
    """``out_dir/segment.json``: the run's settings, its prompts and per arm its mask area and empty frames."""
    summary = {"n_frames": res.n_frames, "image_size": list(size), "arms": arms, "min_area": min_area,
               "chunk": chunk, "prompt_frames": sorted({p.frame for p in res.prompts}),
               "prompts": [{"frame": p.frame, "arm": p.arm, "points": p.points.tolist(), "labels": p.labels.tolist()}
                           for p in res.prompts],
               "area_fraction": res.area_fraction, "empty_frames": res.empty_frames}
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "segment.json", summary, end="", indent=2)
