"""Two tip refiners behind one main network, alone and combined per arm (diagnostic, prints only).

MODEL_A and MODEL_B must hold the same main network (e.g. one trained with the default refiner, the
other resumed from its main stage with another ``tip_refiner`` config). On
each recording it runs both model files' detectors (``Detector.predict``: mirrored windows, the main
network's far tip as a guide; the main network thus runs twice a frame) and scores the jaw tips at the
confidence threshold (PCK at 3/5/10 px, tips matched order-free, a null counted as a miss) for:

- A alone and B alone;
- per arm, the refiner whose two tips are more confident on average.

Usage::

    python benchmarks/perception_refiners.py MODEL_A.pt MODEL_B.pt ROOT:VIDEO [ROOT:VIDEO ...]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from surgcalib.data import load_recording
from surgcalib.perception.detect import Detector
from surgcalib.perception.layout import TIP_IDS, TIP_SLOTS
from surgcalib.perception.metrics import keypoint_errors
from surgcalib.perception.model import load_model

RULES = ("A", "B", "more confident")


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
    det_a, det_b = Detector(a), Detector(b)
    errors: dict[str, list[np.ndarray]] = {r: [] for r in RULES}
    for spec in args.recordings:
        root, video = spec.rsplit(":", 1)
        rec = load_recording(root, int(video), size=None)
        pred = {r: np.full((rec.n_frames, 14, 2), np.nan) for r in RULES}
        for n, image in rec.iter_frames():
            for rule, (uv, conf) in frame_tips(det_a, det_b, image).items():
                for arm, ids in enumerate(np.array(TIP_IDS) - 1):
                    for j, i in enumerate(ids):
                        if conf[arm, j] >= args.threshold:
                            pred[rule][n, i] = uv[arm, j]
        line = []
        for rule in RULES:
            e = keypoint_errors(pred[rule], rec.kp_left[:rec.n_frames])[:, np.array(TIP_IDS).ravel() - 1].ravel()
            errors[rule].append(e[~np.isnan(e)])
            line.append(f"{rule} {(errors[rule][-1] <= 5).mean():.3f}")
        print(f"{spec}: tips PCK@5px " + ", ".join(line), flush=True)
    for rule in RULES:
        e = np.concatenate(errors[rule])
        print(f"{rule}: {len(e)} tips, PCK@3 {(e <= 3).mean():.3f} @5 {(e <= 5).mean():.3f} @10 {(e <= 10).mean():.3f}")


def frame_tips(a: Detector, b: Detector, image: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per rule (tips ``[A, 2, 2]`` raw px, confidences ``[A, 2]``, per arm) on one frame."""
    (uv_a, conf_a, _, _), = a.predict([image])
    (uv_b, conf_b, _, _), = b.predict([image])
    ua, ca, ub, cb = uv_a[TIP_SLOTS], conf_a[TIP_SLOTS], uv_b[TIP_SLOTS], conf_b[TIP_SLOTS]

    def pick(use_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.where(use_b[:, None, None], ub, ua), np.where(use_b[:, None], cb, ca)

    return {"A": (ua, ca), "B": (ub, cb), "more confident": pick(cb.mean(1) > ca.mean(1))}


if __name__ == "__main__":
    main()
