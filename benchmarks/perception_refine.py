"""Does the tip refiner place the jaw tips better than the main network? (prototype benchmark)

Trains a :class:`~surgcalib.perception.refine.TipRefiner` on the labelled tips of the training videos,
then on unseen videos compares the main network's tips with the refined ones (order-free, PCK at
3/5/10 px at the raw size). Usage::

    python benchmarks/perception_refine.py --model MODEL.pt --train-root ROOT --train-videos 0-6 \
        --test-root ROOT2 --test-videos 0-1 [--epochs 12] [--out refiner.pt]
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np
import torch

from surgcalib.cli._options import parse_ids
from surgcalib.data import load_recording
from surgcalib.perception.decode import decode_keypoints
from surgcalib.perception.layout import DETECTED_IDS, rescale_points
from surgcalib.perception.metrics import keypoint_errors
from surgcalib.perception.model import load_model
from surgcalib.perception.refine import RefineTrainConfig, TipRefiner, TipRefinerConfig, frame_scale, refine_tips, train_refiner

TIPS = ((4, 5), (11, 12))


def frames(root, videos, size, max_frames):
    imgs, kps = [], []
    for v in videos:
        rec = load_recording(root, v, size=None)
        idx = np.arange(rec.n_frames)
        if max_frames and len(idx) > max_frames:
            idx = idx[np.linspace(0, len(idx) - 1, max_frames).round().astype(int)]
        for n, im in rec.iter_frames(idx.tolist()):
            fh, fw = im.shape[:2]
            imgs.append(cv2.resize(im, size, interpolation=cv2.INTER_AREA) if (fw, fh) != size else im)
            kps.append(rescale_points(rec.kp_left[n].astype(np.float64), (fw, fh), size))
    return np.stack(imgs), np.stack(kps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--train-root", required=True)
    ap.add_argument("--train-videos", default="0-6")
    ap.add_argument("--test-root", required=True)
    ap.add_argument("--test-videos", default="0-1")
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-frames", type=int, default=150)
    ap.add_argument("--out", default="")
    ap.add_argument("--load", default="", help="skip training, load this refiner file")
    ap.add_argument("--set", default="{}", help="RefineTrainConfig fields as JSON, e.g. '{\"heatmap_sigma\": 3}'")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    mf = load_model(args.model)
    w_in, h_in = mf.config.input_size
    rcfg = TipRefinerConfig()
    size = (int(round(w_in * rcfg.zoom)), int(round(h_in * rcfg.zoom)))
    base = frame_scale(rcfg, w_in, size[0])
    if args.load:
        blob = torch.load(args.load, weights_only=True)
        net = TipRefiner(TipRefinerConfig.from_dict(blob["config"]))
        net.load_state_dict(blob["state_dict"])
        net.eval()
    else:
        t0 = time.perf_counter()
        imgs, kps = frames(args.train_root, parse_ids(args.train_videos), size, args.max_frames)
        tips = np.stack([kps[:, [a - 1, b - 1]] for a, b in TIPS], 1)  # [N, 2 arms, 2, 2]
        print(f"training frames {len(imgs)} at {size}, loaded in {time.perf_counter() - t0:.0f} s")
        cfg = RefineTrainConfig(epochs=args.epochs, **json.loads(args.set))
        net, hist = train_refiner(imgs, tips, cfg, base)
        for h in hist:
            print(h)
        if args.out:
            torch.save({"config": net.config.to_dict(), "state_dict": net.state_dict(), "history": hist}, args.out)
    # evaluation
    imgs, kps = frames(args.test_root, parse_ids(args.test_videos), size, None)
    coarse = np.full((len(imgs), 14, 2), np.nan)
    with torch.no_grad():
        for i in range(0, len(imgs), 8):
            x = np.stack([cv2.resize(im, (w_in, h_in), interpolation=cv2.INTER_AREA) for im in imgs[i:i + 8]])
            o = mf.model(torch.from_numpy(x).permute(0, 3, 1, 2).float() / 255)
            kp = decode_keypoints(o.heatmap, o.offset, mf.config.head_stride)
            uv = rescale_points(kp.uv.numpy().astype(np.float64), (w_in, h_in), size)
            conf = kp.confidence.numpy()
            for k, idd in enumerate(DETECTED_IDS):
                ok = conf[:, k] >= 0.3
                coarse[i:i + 8][ok, idd - 1] = uv[ok, k]
    refined, anyconf, fallback, near = coarse.copy(), coarse.copy(), coarse.copy(), coarse.copy()
    t0 = time.perf_counter()
    for f in range(len(imgs)):
        t = np.stack([coarse[f, [a - 1, b - 1]] for a, b in TIPS])
        ok = np.isfinite(t).all(-1)
        t = np.where(ok[..., None], t, t[:, ::-1])  # a null tip takes its sibling's place
        arms = np.isfinite(t).all((1, 2))
        if not arms.any():
            continue
        r, c = refine_tips(net, imgs[f], t[arms], base)
        for j, a in enumerate(np.flatnonzero(arms)):
            for s, idd in enumerate(TIPS[a]):
                refined[f, idd - 1] = r[j, s] if c[j, s] >= 0.3 else np.nan
                anyconf[f, idd - 1] = r[j, s]
                if c[j, s] >= 0.3:
                    fallback[f, idd - 1] = r[j, s]
                main_tips = coarse[f, [i - 1 for i in TIPS[a]]]
                if np.nanmin(np.linalg.norm(main_tips - r[j, s], axis=-1)) <= 6:
                    near[f, idd - 1] = r[j, s]
    dt = time.perf_counter() - t0
    scale = np.array([640 / size[0], 512 / size[1]])  # report at SurgPose's 640x512 (= size by default)
    for name, pred in (("main network", coarse), ("refined", refined), ("refined, any confidence", anyconf),
                       ("refined where confident, else main", fallback),
                       ("refined where within 6 px of a main tip, else main", near)):
        e = keypoint_errors(pred * scale, kps * scale)[:, [3, 4, 10, 11]].ravel()
        e = e[~np.isnan(e)]
        print(f"{name}: tips n={len(e)} PCK@3 {(e <= 3).mean():.3f} @5 {(e <= 5).mean():.3f} "
              f"@10 {(e <= 10).mean():.3f} median {np.median(e):.2f} px")
    print(f"refiner time {1000 * dt / len(imgs):.1f} ms/frame (both arms)")


if __name__ == "__main__":
    main()
