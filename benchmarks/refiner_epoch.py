"""Time one tip-refiner epoch (wall, user and system CPU) at one torch thread, with or without
:func:`surgcalib.runtime.retain_freed_memory` (what ``fit_refiner`` does before it trains).

Trains the default refiner (or one with ``--crop`` px windows) for one epoch on ``--videos`` of ROOT
exactly as ``train-perception`` collects them. Usage::

    python benchmarks/refiner_epoch.py ROOT --videos 2,3 [--crop 160] [--plain]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import time

import torch

from surgcalib.cli._options import parse_ids
from surgcalib.data import load_recording
from surgcalib.perception.dataset import frames_from_recordings
from surgcalib.perception.refine_train import train_refiner
from surgcalib.perception.train import PerceptionTrainConfig, tip_size
from surgcalib.perception.window import frame_scale
from surgcalib.runtime import retain_freed_memory


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("root")
    ap.add_argument("--videos", required=True)
    ap.add_argument("--crop", type=int, help="window side (default: the default refiner's)")
    ap.add_argument("--plain", action="store_true", help="leave glibc's allocator as it is")
    args = ap.parse_args()
    retained = False if args.plain else retain_freed_memory()
    torch.set_num_threads(1)
    cfg = PerceptionTrainConfig()
    refiner = cfg.tip_refiner.refiner if args.crop is None else dataclasses.replace(cfg.tip_refiner.refiner,
                                                                                    crop_size=args.crop)
    cfg.tip_refiner = dataclasses.replace(cfg.tip_refiner, refiner=refiner, epochs=1)
    recs = [load_recording(args.root, v, size=None) for v in parse_ids(args.videos)]
    frames = frames_from_recordings(recs, cfg.model.input_size, None, cfg.frame_step, cfg.max_frames_per_video,
                                    tip_size=tip_size(cfg))
    base = frame_scale(refiner, cfg.model.input_size[0], tip_size(cfg)[0])
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    train_refiner(frames.tip_images, frames.tip_points, cfg.tip_refiner, base, masks=frames.masks,
                  has_mask=frames.has_mask, progress=False)
    wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
    print(f"{refiner.crop_size} px windows, freed memory {'retained' if retained else 'as glibc does'}: one epoch "
          f"{wall:.1f} s wall, user {r1.ru_utime - r0.ru_utime:.1f} s, system {r1.ru_stime - r0.ru_stime:.1f} s, "
          f"peak RSS {r1.ru_maxrss / 1e6:.2f} GB")


if __name__ == "__main__":
    main()
