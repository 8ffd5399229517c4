"""Accuracy of detected keypoints and masks against ground truth.

- Keypoint error per id in pixels; the two tips of an arm are matched without regard to order (the
  assignment with the smaller summed error), as the evaluation protocol does.
- PCK@t: the fraction of labelled points detected within t px; a point the detector left null counts
  as a miss.
- Mask IoU per arm, pooled over all frames (sum of intersections / sum of unions).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from surgcalib.perception.layout import TIP_IDS

#: cost of leaving a labelled tip without a detection, when matching tips (more than any distance)
_MISS_COST = 1e9


def _match_cost(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Per frame the cost of pairing detection ``p [N, 2]`` with label ``g [N, 2]``: the distance; 0 where
    there is no label (nothing to match); ``_MISS_COST`` where a labelled tip has no detection."""
    d = np.linalg.norm(p - g, axis=-1)
    labelled = np.isfinite(g).all(-1)
    return np.where(~labelled, 0.0, np.where(np.isfinite(p).all(-1), d, _MISS_COST))


def match_tips(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``pred`` with each arm's two tips swapped where that lowers their summed error to ``gt``.

    A tip without a label adds nothing to the sum and a labelled tip without a detection adds a miss,
    so an arm with one labelled tip gets its nearer detection, and a detected tip goes to the nearer
    label when the other is not detected.

    Args:
        pred, gt: ``[N, 14, 2]`` indexed by id - 1, NaN = missing.

    Returns:
        A float64 copy of ``pred``.
    """
    pred = np.array(pred, dtype=np.float64, copy=True)
    gt = np.asarray(gt, dtype=np.float64)
    for a, b in TIP_IDS:
        i, j = a - 1, b - 1
        straight = _match_cost(pred[:, i], gt[:, i]) + _match_cost(pred[:, j], gt[:, j])
        swapped = _match_cost(pred[:, j], gt[:, i]) + _match_cost(pred[:, i], gt[:, j])
        swap = swapped < straight
        pi, pj = pred[:, i].copy(), pred[:, j].copy()
        pred[swap, i], pred[swap, j] = pj[swap], pi[swap]
    return pred


def keypoint_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-point pixel errors with order-free tips (:func:`match_tips`).

    Args:
        pred: ``[N, 14, 2]`` detections indexed by id - 1, NaN = not detected.
        gt: ``[N, 14, 2]`` labels, NaN = not labelled.

    Returns:
        ``[N, 14]`` error in px; NaN where there is no label, +inf where labelled but not detected.
    """
    gt = np.asarray(gt, dtype=np.float64)
    pred = match_tips(pred, gt)
    err = np.linalg.norm(pred - gt, axis=-1)
    labelled = np.isfinite(gt).all(-1)
    missed = labelled & ~np.isfinite(pred).all(-1)
    err[missed] = np.inf
    err[~labelled] = np.nan
    return err


@dataclass
class KeypointReport:
    """Per-id keypoint accuracy."""

    thresholds: tuple[float, ...]
    ids: list[int]
    n_labelled: dict[int, int] = field(default_factory=dict)
    detected: dict[int, float] = field(default_factory=dict)
    """Fraction of labelled points that were detected (not null)."""
    pck: dict[int, dict[float, float]] = field(default_factory=dict)
    mean_px: dict[int, float] = field(default_factory=dict)
    """Mean error over detected points."""
    median_px: dict[int, float] = field(default_factory=dict)


def keypoint_report(pred: np.ndarray, gt: np.ndarray, ids: list[int],
                    thresholds: tuple[float, ...] = (3.0, 5.0, 10.0)) -> KeypointReport:
    """PCK, detection rate, mean and median error per id (see :func:`keypoint_errors`)."""
    err = keypoint_errors(pred, gt)
    rep = KeypointReport(tuple(thresholds), list(ids))
    for i in ids:
        e = err[:, i - 1]
        e = e[~np.isnan(e)]
        rep.n_labelled[i] = int(e.size)
        fin = e[np.isfinite(e)]
        rep.detected[i] = float(fin.size / e.size) if e.size else float("nan")
        rep.pck[i] = {t: float((e <= t).mean()) if e.size else float("nan") for t in thresholds}
        rep.mean_px[i] = float(fin.mean()) if fin.size else float("nan")
        rep.median_px[i] = float(np.median(fin)) if fin.size else float("nan")
    return rep


class MaskIoU:
    """Accumulates per-arm intersection and union over frames (values = arm numbers)."""

    def __init__(self, values: tuple[int, ...] = (1, 3)):
        self.values = values
        self.inter = {v: 0 for v in values}
        self.union = {v: 0 for v in values}

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """Add one frame: ``uint8 [H, W]`` masks of the same size."""
        for v in self.values:
            p, g = pred == v, gt == v
            self.inter[v] += int((p & g).sum())
            self.union[v] += int((p | g).sum())

    def iou(self) -> dict[int, float]:
        """IoU per arm value (NaN where neither mask ever had the arm)."""
        return {v: (self.inter[v] / self.union[v]) if self.union[v] else float("nan") for v in self.values}
