"""Where the jaw-tip errors of a perception model come from (diagnostic, prints only).

On one recording: tip PCK at 3/5/10 px for several second-peak thresholds of the decoder (the rule that
puts both tips on one peak when the second is weak) and without the offset head, the mean signed error of
tips and of the other points (a coordinate-mapping bug would show as a bias), the tip error along the
pivot->tip direction and towards the other tip (a tip sits on its jaw's inner face) and the labelled tip
separation. With a tip refiner in the model file, its tips: for several second-peak thresholds; without
looking at the mirrored windows too; without the main network's far tip as a guide for a missed second
tip, both with the detector's windows and with each window centred on the labelled tips (what the main
network's placement of the windows costs); after a second pass (the window re-centred on its own tips);
for a refiner with the arm-mask input, with the labelled masks in place of the predicted ones (what the
mask errors cost). Then per band of labelled tip separation the share of tips within 5 px and of arms
whose two tips were put on one peak, per outcome of a tip (within 5 px, 5-10 px, beyond 10 px, null)
how often the arm's predicted mask misses that tip or gives it to the other arm, per band of the
main network's error of the tip (where it put the window) how many the refiner brings within 5 px, and
per band of the tip's distance to the other instrument's labelled mask how many are within 5 px, and
where the tips more than 5 px off land (own arm, other arm, background; near the other arm's tips).
``--quick`` runs only the detector's own variant, the one with the labelled masks and the two without
the guide. Run it on a training video as well as an unseen one: equal errors mean the model underfits
the tips rather than overfitting them. Usage::

    python benchmarks/perception_tips.py MODEL.pt ROOT [--video 0] [--quick]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch

from surgcalib.arms import N_KEYPOINT_IDS
from surgcalib.data import load_recording
from surgcalib.perception.decode import arm_probabilities, decode_keypoints
from surgcalib.perception.layout import (
    DETECTED_IDS,
    TIP_IDS,
    mask_values_to_classes,
    rescale_points,
)
from surgcalib.perception.metrics import keypoint_errors, match_tips
from surgcalib.perception.model import load_model
from surgcalib.perception.refine import refine_frame_tips


#: indices (id - 1) of the jaw tips and of the other detected points
TIPS, OTHERS = [3, 4, 10, 11], [0, 1, 2, 7, 8, 9]


def main() -> None:
    args = _parser().parse_args()
    torch.set_num_threads(1)
    mf = load_model(args.model)
    w, h = mf.config.input_size
    rec = load_recording(args.root, args.video, size=None)
    raws, gt, true_masks = _frames(rec, (w, h))
    H, O, P = _network(mf, [cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in raws])
    raw = (rec.size[0], rec.size[1])
    _second_peaks(mf, H, O, gt, (w, h), raw, args.threshold)
    kp = decode_keypoints(H, O, mf.config.head_stride)
    pred = rescale_points(kp.uv.numpy().astype(np.float64), (w, h), raw)
    full = np.full((len(gt), N_KEYPOINT_IDS, 2), np.nan)
    for k, i in enumerate(DETECTED_IDS):
        full[:, i - 1] = pred[:, k]
    _error_directions(match_tips(full, gt) - gt, gt)
    sep = np.linalg.norm(gt[:, 3] - gt[:, 4], axis=-1)
    sep = sep[np.isfinite(sep)]
    print("labelled PSM1 tip separation, 10/50/90th percentile (px):", np.percentile(sep, [10, 50, 90]).round(1))
    full_conf = np.full((len(gt), N_KEYPOINT_IDS), np.nan)
    full_conf[:, np.array(DETECTED_IDS) - 1] = kp.confidence.numpy()
    by_separation("main network", np.where((full_conf >= args.threshold)[..., None], full, np.nan), gt)
    if mf.refiner is not None:
        labelled = np.stack(true_masks) if len(true_masks) == len(raws) else None
        refined(mf, raws, full, full_conf, P, labelled, gt, args.threshold, args.quick)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("root")
    ap.add_argument("--video", type=int, default=0)
    ap.add_argument("--threshold", type=float, default=0.3)
    ap.add_argument("--quick", action="store_true",
                    help="of the refiner's variants only the detector's own, the one with the labelled masks and the "
                         "two without the guide")
    return ap


def _frames(rec, size: tuple[int, int]) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray]]:
    """``(raw frames, labels [N, ids, 2], labelled arm masks [2, h, w] at the input size, where present)``."""
    w, h = size
    raws, gts, true_masks = [], [], []
    for n, im in rec.iter_frames():
        raws.append(im)
        gts.append(rec.kp_left[n])
        m = rec.mask(n)
        if m is not None:
            c = cv2.resize(mask_values_to_classes(m), (w, h), interpolation=cv2.INTER_NEAREST)
            true_masks.append(np.stack([c == 1, c == 2]).astype(np.float32))
    return raws, np.stack(gts), true_masks


def _network(mf, imgs: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """``(heatmaps, offsets, arm probabilities)`` of the main network on the input-size frames."""
    heats, offs, arm_probs = [], [], []
    with torch.no_grad():
        for i in range(0, len(imgs), 8):
            x = torch.from_numpy(np.stack(imgs[i:i + 8])).permute(0, 3, 1, 2).float() / 255
            o = mf.model(x)
            heats.append(o.heatmap)
            offs.append(o.offset)
            arm_probs.append(arm_probabilities(o.mask).numpy())
    return torch.cat(heats), torch.cat(offs), np.concatenate(arm_probs)


def _second_peaks(mf, H: torch.Tensor, O: torch.Tensor, gt: np.ndarray, size: tuple[int, int], raw: tuple[int, int],
                  threshold: float) -> None:
    """Print the tips' and the other points' PCK per second-peak threshold, and without the offsets."""
    w, h = size
    tips, others = TIPS, OTHERS
    variants = [(f"second_peak {sp}", sp, O) for sp in (0.3, 0.2, 0.1, 0.05)]
    variants.append(("no offsets (cell centres), second_peak 0.3", 0.3, torch.zeros_like(O)))
    for name, sp, off in variants:
        kp = decode_keypoints(H, off, mf.config.head_stride, second_peak=sp)
        uv = rescale_points(kp.uv.numpy().astype(np.float64), (w, h), raw)
        conf = kp.confidence.numpy()
        pred = np.full((len(gt), N_KEYPOINT_IDS, 2), np.nan)
        for k, i in enumerate(DETECTED_IDS):
            ok = conf[:, k] >= threshold
            pred[ok, i - 1] = uv[ok, k]
        e = keypoint_errors(pred, gt)
        t = e[:, tips].ravel()
        t = t[~np.isnan(t)]
        nt = e[:, others].ravel()
        nt = nt[~np.isnan(nt)]
        print(f"{name}: tips PCK@3 {(t <= 3).mean():.3f} @5 {(t <= 5).mean():.3f} @10 {(t <= 10).mean():.3f}"
              f" median {np.median(t[np.isfinite(t)]):.2f} px; other points PCK@5 {(nt <= 5).mean():.3f}")


def _error_directions(d: np.ndarray, gt: np.ndarray) -> None:
    """Print the matched errors ``d`` (prediction - label) by direction: mean signed, along pivot -> tip,
    towards the other tip."""
    err = np.linalg.norm(d, axis=-1)
    tips, others = TIPS, OTHERS
    for name, idx in (("tips", tips), ("other points", others)):
        dd, ee = d[:, idx].reshape(-1, 2), err[:, idx].ravel()
        m = np.isfinite(ee) & (ee < 15)
        print(f"{name}: mean signed error of matches < 15 px {dd[m].mean(0).round(2)} px (n {m.sum()}), "
              f"median |error| {np.median(ee[m]):.2f} px")
    for arm, piv, ids in (("PSM1", 2, (3, 4)), ("PSM3", 9, (10, 11))):
        for t in ids:
            v = gt[:, t] - gt[:, piv]
            u = v / np.linalg.norm(v, axis=-1, keepdims=True)
            along = (d[:, t] * u).sum(-1)
            m = np.isfinite(along) & (err[:, t] < 15)
            print(f"{arm} id {t + 1}: error along pivot->tip mean {along[m].mean():.2f} px, median {np.median(along[m]):.2f} px")
        a, b = ids
        w = gt[:, [b, a]] - gt[:, [a, b]]
        n = np.linalg.norm(w, axis=-1, keepdims=True)
        w = np.where(n > 0, w / np.where(n > 0, n, 1.0), np.nan)  # coincident tips: no direction
        towards = (d[:, [a, b]] * w).sum(-1).ravel()
        m = np.isfinite(towards) & (err[:, [a, b]].ravel() < 15)
        print(f"{arm} tips: error towards the other tip mean {towards[m].mean():.2f} px (n {m.sum()})")


def refined(mf, raws, main_uv, main_conf, arm_probs, true_masks, gt, threshold, quick=False) -> None:
    """The tip refiner's tips (each window also seen mirrored, as the detector does): second-peak
    thresholds, without mirroring, a second pass, without the main network's far tip as a guide (also with
    the windows centred on the labelled tips), with the labelled masks instead of the predicted ones (a
    refiner with the arm-mask input, on a recording with masks), errors by tip separation and by the
    predicted mask at the tip."""
    pairs = np.array(TIP_IDS) - 1  # [arm, 2] indices into the 14 ids

    def run(second_peak=0.3, passes=1, guide=True, masks=arm_probs, mirror=True, labelled_centre=False):
        pred = np.full((len(gt), N_KEYPOINT_IDS, 2), np.nan)
        for f, im in enumerate(raws):
            uv, c = main_uv[f][pairs], main_conf[f][pairs]
            if labelled_centre:  # each arm's window on its labelled tips (the main network's where unlabelled)
                for a, ids in enumerate(pairs):
                    ok = np.isfinite(gt[f, ids]).all(1)
                    if ok.any():
                        uv[a] = gt[f, ids][ok].mean(0)
            for _ in range(passes):
                uv, c, _ = refine_frame_tips(mf.refiner, im, uv, mf.config.input_size, arm_masks=masks[f],
                                             confidence=c if guide else None, second_peak=second_peak, mirror=mirror)
            for a, ids in enumerate(pairs):
                for j, i in enumerate(ids):
                    if c[a, j] >= threshold:
                        pred[f, i] = uv[a, j]
        return pred

    # (name, arguments of run); no arguments is what the detector does
    variants = [("refined, second_peak 0.3", {})]
    if mf.refiner.config.arm_mask and true_masks is not None:
        variants.append(("refined with the labelled masks, second_peak 0.3", {"masks": true_masks}))
    variants += [("refined, second_peak 0.3, no guide", {"guide": False}),
                 ("refined, windows on the labelled tips' midpoint, no guide", {"guide": False, "labelled_centre": True})]
    if not quick:
        variants += [("refined, second_peak 0.3, not mirrored", {"mirror": False}),
                     ("refined, second_peak 0.2", {"second_peak": 0.2}),
                     ("refined, second_peak 0.1", {"second_peak": 0.1}),
                     ("refined twice, second_peak 0.3", {"passes": 2})]
    for name, kwargs in variants:
        pred = run(**kwargs)
        e = keypoint_errors(pred, gt)[:, pairs.ravel()].ravel()
        e = e[~np.isnan(e)]
        print(f"{name}: tips PCK@3 {(e <= 3).mean():.3f} @5 {(e <= 5).mean():.3f} @10 {(e <= 10).mean():.3f} "
              f"median {np.median(e):.2f} px")
        if not kwargs:
            by_separation("refined", pred, gt)
            by_mask("refined", pred, gt, arm_probs, mf.config.input_size, raws[0].shape[1::-1])
            by_main_error("refined", pred, np.where((main_conf >= threshold)[..., None], main_uv, np.nan), gt)
            if true_masks is not None:
                by_other_instrument("refined", pred, gt, true_masks, mf.config.input_size, raws[0].shape[1::-1])
                by_landing("refined", pred, gt, true_masks, mf.config.input_size, raws[0].shape[1::-1])


def by_main_error(name: str, pred: np.ndarray, main: np.ndarray, gt: np.ndarray) -> None:
    """Per band of the main network's error of the same tip (its window placement), the share of tips in
    the band and of them the share within 5 px after refinement (``pred``, ``main``: ``[N, 14, 2]``)."""
    idx = (np.array(TIP_IDS) - 1).ravel()
    e, em = keypoint_errors(pred, gt)[:, idx].ravel(), keypoint_errors(main, gt)[:, idx].ravel()
    ok = ~np.isnan(e)
    e, em = e[ok], em[ok]
    for lo, hi, band in ((-1, 5, "0-5 px"), (5, 10, "5-10 px"), (10, np.inf, "beyond 10 px or null")):
        s = (em > lo) & (em <= hi)
        print(f"{name}, main network's tip {band}: share {s.mean():.3f}, within 5 px {(e[s] <= 5).mean():.3f}")


def labelled_tips(pred: np.ndarray, gt: np.ndarray, input_size: tuple[int, int], raw_size: tuple[int, int]):
    """Per labelled tip (frame, arm, error of ``pred`` in raw px (inf = null), its input pixel x, y)."""
    e = keypoint_errors(pred, gt)
    at = rescale_points(gt, raw_size, input_size)
    w, h = input_size
    for f in range(len(gt)):
        for a, ids in enumerate(np.array(TIP_IDS) - 1):
            for i in ids:
                if not np.isnan(e[f, i]):
                    x, y = np.clip(np.round(at[f, i]).astype(int), 0, [w - 1, h - 1])
                    yield f, a, e[f, i], x, y


def by_other_instrument(name: str, pred: np.ndarray, gt: np.ndarray, true_masks: np.ndarray,
                        input_size: tuple[int, int], raw_size: tuple[int, int]) -> None:
    """Per band of a labelled tip's distance to the other arm's labelled mask (``true_masks [N, 2, h, w]``
    at the input size; distances in input px), the number of tips, their PCK@5px and their misses (jaws
    over or beside the other instrument against jaws in the clear)."""
    rows, dist, key = [], None, None
    for f, a, err, x, y in labelled_tips(pred, gt, input_size, raw_size):
        if key != (f, a):
            other = true_masks[f, 1 - a] > 0.5
            dist = cv2.distanceTransform((~other).astype(np.uint8), cv2.DIST_L2, 3) if other.any() else None
            key = (f, a)
        rows.append((err, np.inf if dist is None else dist[y, x]))
    err, d = (np.array(c) for c in zip(*rows))
    for lo, hi in ((0, 5), (5, 10), (10, 20), (20, 40), (40, np.inf)):
        m = (d >= lo) & ((d < hi) | (hi == np.inf))  # the last band also holds frames without the other arm
        if m.any():
            print(f"{name}, tips {lo}-{hi} input px from the other instrument's labelled mask: n {m.sum()}, "
                  f"PCK@5 {(err[m] <= 5).mean():.3f}, misses {(err[m] > 5).sum()}")


def by_landing(name: str, pred: np.ndarray, gt: np.ndarray, true_masks: np.ndarray, input_size: tuple[int, int],
               raw_size: tuple[int, int]) -> None:
    """Where the tips more than 5 px off land (``pred``/``gt`` ``[N, 14, 2]``, tips matched order-free): on
    the arm's own labelled mask, the other arm's or the background (``true_masks [N, 2, h, w]`` at the input
    size), and how many within 8 px of one of the other arm's labelled tips; per band of error."""
    pairs = np.array(TIP_IDS) - 1
    m = match_tips(pred, gt)
    err = keypoint_errors(pred, gt)
    at = rescale_points(m, raw_size, input_size)
    w, h = input_size
    rows = []
    for f in range(len(gt)):
        for a, ids in enumerate(pairs):
            for i in ids:
                if not (err[f, i] > 5) or not np.isfinite(err[f, i]):
                    continue
                x, y = np.clip(np.round(at[f, i]).astype(int), 0, [w - 1, h - 1])
                where = "own" if true_masks[f, a, y, x] > 0.5 else "other" if true_masks[f, 1 - a, y, x] > 0.5 else "bg"
                d = np.linalg.norm(gt[f, pairs[1 - a]] - m[f, i], axis=-1)
                rows.append((err[f, i], where, bool(np.nanmin(d, initial=np.inf) < 8)))
    if not rows:
        return
    for lo, hi in ((5, 10), (10, 20), (20, 50), (50, np.inf)):
        sel = [r for r in rows if lo < r[0] <= hi]
        if sel:
            print(f"{name}, tips {lo}-{hi} px off: n {len(sel)}, on the own arm's labelled mask "
                  f"{sum(r[1] == 'own' for r in sel)}, the other arm's {sum(r[1] == 'other' for r in sel)}, background "
                  f"{sum(r[1] == 'bg' for r in sel)}; within 8 px of the other arm's tip {sum(r[2] for r in sel)}")


def by_mask(name: str, pred: np.ndarray, gt: np.ndarray, arm_probs: np.ndarray, input_size: tuple[int, int],
            raw_size: tuple[int, int]) -> None:
    """Per outcome of the labelled tips (within 5 px, 5-10 px, beyond 10 px, null) the share where the
    arm's predicted mask is below 0.5 everywhere within 2 input px of the tip, and the share where the
    other arm's mask is above 0.5 there (the main network gave the jaws to the other instrument)."""
    rows = []
    for f, a, err, x, y in labelled_tips(pred, gt, input_size, raw_size):
        near = (slice(max(y - 2, 0), y + 3), slice(max(x - 2, 0), x + 3))
        rows.append((err, arm_probs[f, a][near].max() < 0.5, arm_probs[f, 1 - a][near].max() > 0.5))
    err, own_missing, other = (np.array(c) for c in zip(*rows))
    for label, sel in (("within 5 px", err <= 5), ("5-10 px", (err > 5) & (err <= 10)),
                       ("beyond 10 px", np.isfinite(err) & (err > 10)), ("null", np.isinf(err))):
        if sel.any():
            print(f"{name}, tips {label}: n {sel.sum()}, own mask missing at the tip {own_missing[sel].mean():.2f}, "
                  f"other arm's mask there {other[sel].mean():.2f}")


def by_separation(name: str, pred: np.ndarray, gt: np.ndarray) -> None:
    """Tips PCK@5px and the share of arms with both tips on one peak, by labelled tip separation."""
    pairs = np.array(TIP_IDS) - 1
    e = keypoint_errors(pred, gt)[:, pairs.ravel()]  # [N, 4]
    merged = np.repeat(np.stack([np.linalg.norm(pred[:, a] - pred[:, b], axis=-1) < 1e-6 for a, b in pairs], 1), 2, 1)
    sep = np.repeat(np.stack([np.linalg.norm(gt[:, a] - gt[:, b], axis=-1) for a, b in pairs], 1), 2, 1)
    for lo, hi in ((0, 8), (8, 16), (16, 30), (30, 60), (60, np.inf)):
        m = (sep >= lo) & (sep < hi) & ~np.isnan(e)
        if m.any():
            print(f"{name}, labelled tips {lo}-{hi} px apart: n {m.sum()}, PCK@5 {(e[m] <= 5).mean():.3f}, "
                  f"on one peak {merged[m].mean():.2f}")


if __name__ == "__main__":
    main()
