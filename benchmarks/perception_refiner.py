"""Train only a tip refiner, behind the main network of an existing model file (for refiner experiments).

The refiner learns from labelled windows, not from the main network's output, so a refiner setting can
be tried without retraining the main network: this trains the refiner of ``--config`` (its
``tip_refiner`` part, its ``seed``, ``frame_step`` and ``max_frames_per_video``) on the training videos
exactly as ``train-perception`` does (one torch thread, the same data and calls; with the main network's
seed it gives the refiner that ``train-perception`` would train beside it), and writes a model file
holding MAIN's network and the new refiner. Checkpoints after every epoch beside ``--out``
(``OUT.tips.ckpt``); ``--resume`` continues. Two such runs fit on two cores at once (45-48 min each
for the default 20 epochs on a 2-core AMD EPYC), or one with ``--threads 2`` (then not
bitwise the refiner that ``train-perception`` trains, which runs it on one thread). Usage::

    python benchmarks/perception_refiner.py MAIN.pt ROOT --videos 0-6 --config C.yaml --out D/model.pt
        [--resume] [--threads N]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from surgcalib.cli._options import parse_ids
from surgcalib.data import load_recording
from surgcalib.dataclass_io import to_dict
from surgcalib.errors import ConfigError
from surgcalib.perception.dataset import frames_from_recordings
from surgcalib.perception.model import load_model, save_model
from surgcalib.perception.train import PerceptionTrainConfig, fit_refiner, tip_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("main", type=Path, help="model file whose main network the refiner goes behind")
    ap.add_argument("root", type=Path, help="training data root")
    ap.add_argument("--videos", required=True)
    ap.add_argument("--config", type=Path, help="train-perception config (YAML/JSON); default: the defaults")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: as train-perception trains it)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = PerceptionTrainConfig.from_file(args.config) if args.config else PerceptionTrainConfig()
    if cfg.tip_refiner.epochs <= 0:
        raise ConfigError(f"{args.config}: tip_refiner.epochs is 0: there is no refiner to train")
    mf = load_model(args.main)
    if tuple(mf.config.input_size) != tuple(cfg.model.input_size):
        raise ConfigError(f"{args.main}: main network input {mf.config.input_size}, config {cfg.model.input_size}")
    videos = parse_ids(args.videos)
    recs = [load_recording(args.root, v, size=None) for v in videos]
    frames = frames_from_recordings(recs, cfg.model.input_size, None, cfg.frame_step, cfg.max_frames_per_video,
                                    tip_size=tip_size(cfg))
    t0 = time.perf_counter()
    refiner, hist = fit_refiner(frames, cfg, args.out, args.resume, True)
    save_model(args.out, mf.model, {**mf.train_info, "tip_refiner_history": hist,
                                    "tip_refiner_config": to_dict(cfg.tip_refiner), "tip_refiner_seed": cfg.seed,
                                    "tip_refiner_data": {"root": str(args.root), "videos": videos},
                                    "main_network_from": str(args.main)}, refiner)
    print(f"wrote {args.out}: refiner {len(hist)} epochs, {hist[-1]['wall_time_s'] / 60:.1f} min of training "
          f"({(time.perf_counter() - t0) / 60:.1f} min in this call)")


if __name__ == "__main__":
    main()
