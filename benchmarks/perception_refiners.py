"""Two tip refiners behind one main network, alone and combined per arm (diagnostic, prints only).

MODEL_A and MODEL_B must hold the same main network (e.g. one trained with the default upright refiner
windows, the other resumed from its main stage with ``tip_refiner: {refiner: {orient: true}}``). On
each recording it runs the main network once per frame and then both refiners as the detector does
(mirrored windows, the main network's far tip as a guide, confidence threshold), and scores the jaw tips
(PCK at 3/5/10 px, tips matched order-free, a null counted as a miss) for:

- A alone and B alone;
- per arm, the refiner whose two tips are more confident on average;
- per arm, B where the main network's jaw pivot is confident (``PIVOT_MIN_CONFIDENCE``; an oriented
  refiner turns its window along the jaw axis only there), A elsewhere;
- per arm, the more confident of the two where the pivot is confident, A elsewhere.

Usage::

    python benchmarks/perception_refiners.py MODEL_A.pt MODEL_B.pt ROOT:VIDEO [ROOT:VIDEO ...]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch

from surgcalib.data import load_recording
from surgcalib.perception.decode import arm_probabilities, decode_keypoints
from surgcalib.perception.detect import REFINE_MIN_CONFIDENCE, seen_pivots
from surgcalib.perception.layout import PIVOT_SLOTS, TIP_IDS, TIP_SLOTS, rescale_points
from surgcalib.perception.metrics import keypoint_errors
from surgcalib.perception.model import load_model
from surgcalib.perception.refine import refine_frame_tips

RULES = ("A", "B", "more confident", "B where the pivot is seen", "more confident where the pivot is seen")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model_a")
    ap.add_argument("model_b")
    ap.add_argument("recordings", nargs="+", help="ROOT:VIDEO")
    ap.add_argument("--threshold", type=float, default=0.3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    a, b = load_model(args.model_a), load_model(args.model_b)
    if a.config != b.config or any(not torch.equal(v, b.model.state_dict()[k]) for k, v in a.model.state_dict().items()):
        raise SystemExit(f"{args.model_a} and {args.model_b} hold different main networks")
    if a.refiner is None or b.refiner is None:
        raise SystemExit("both model files need a tip refiner")
    errors: dict[str, list[np.ndarray]] = {r: [] for r in RULES}
    for spec in args.recordings:
        root, video = spec.rsplit(":", 1)
        rec = load_recording(root, int(video), size=None)
        pred = {r: np.full((rec.n_frames, 14, 2), np.nan) for r in RULES}
        for n, image in rec.iter_frames():
            for rule, (uv, conf, arms) in frame_tips(a, b, image).items():
                for k, arm in enumerate(arms):
                    for j, i in enumerate(np.array(TIP_IDS[arm]) - 1):
                        if conf[k, j] >= args.threshold:
                            pred[rule][n, i] = uv[k, j]
        line = []
        for rule in RULES:
            e = keypoint_errors(pred[rule], rec.kp_left[:rec.n_frames])[:, np.array(TIP_IDS).ravel() - 1].ravel()
            errors[rule].append(e[~np.isnan(e)])
            line.append(f"{rule} {(errors[rule][-1] <= 5).mean():.3f}")
        print(f"{spec}: tips PCK@5px " + ", ".join(line), flush=True)
    for rule in RULES:
        e = np.concatenate(errors[rule])
        print(f"{rule}: {len(e)} tips, PCK@3 {(e <= 3).mean():.3f} @5 {(e <= 5).mean():.3f} @10 {(e <= 10).mean():.3f}")


def frame_tips(a, b, image: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per rule (tips ``[k, 2, 2]`` raw px, confidences ``[k, 2]``, the k arms in view) on one frame."""
    w, h = a.config.input_size
    x = torch.from_numpy(cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA))[None].permute(0, 3, 1, 2)
    with torch.no_grad():
        out = a.model(x.float() / 255)
    kp = decode_keypoints(out.heatmap, out.offset, a.config.head_stride)
    uv = rescale_points(kp.uv.numpy()[0].astype(np.float64), (w, h), image.shape[1::-1])
    conf = kp.confidence.numpy()[0]
    prob = arm_probabilities(out.mask).numpy()[0]
    arms = np.flatnonzero(conf[TIP_SLOTS].max(1) >= REFINE_MIN_CONFIDENCE)
    tips, pivots = TIP_SLOTS[arms], seen_pivots(uv[PIVOT_SLOTS[arms]], conf[PIVOT_SLOTS[arms]])
    ua, ca = refine_frame_tips(a.refiner, image, uv[tips], (w, h), arm_masks=prob[arms], confidence=conf[tips],
                               mirror=True, pivots=pivots)
    ub, cb = refine_frame_tips(b.refiner, image, uv[tips], (w, h), arm_masks=prob[arms], confidence=conf[tips],
                               mirror=True, pivots=pivots)

    def pick(use_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.where(use_b[:, None, None], ub, ua), np.where(use_b[:, None], cb, ca), arms

    surer, seen = cb.mean(1) > ca.mean(1), np.isfinite(pivots).all(1)
    return {"A": (ua, ca, arms), "B": (ub, cb, arms), "more confident": pick(surer),
            "B where the pivot is seen": pick(seen), "more confident where the pivot is seen": pick(surer & seen)}


if __name__ == "__main__":
    main()
