"""Instrument-model benchmark: silhouette accuracy vs exact geometry, and appearance fitting on twin frames.

1. Silhouette: the procedural LND rendered with 5k / 20k / 50k Gaussians at 70, 100 and 150 mm, against
   exact ray casting of the same geometry (tests/instrument/analytic.py): IoU of alpha > 0.5 and the
   mean edge offset (area difference / perimeter, px; > 0 = rendered silhouette too large).
2. Appearance fit: a digital-twin recording (`surgcalib synth`, realistic noise), `surgcalib model fit`
   on 3 of every 4 frames, masked L1 colour error on the held-out frames before (the untextured
   procedural model) and after, with (a) the twin's true poses and (b) the reported kinematics mapped by
   the true T_cam_base (poses off by the twin's kinematic errors, as on real data).

Usage: ``python benchmarks/instrument.py [--frames 24] [--iters 60] [--out benchmarks/results/instrument/model.md]``
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from instrument.analytic import visible_parts  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from surgcalib.cli import load_commands  # noqa: E402
from surgcalib.data import Calibration, write_calibration  # noqa: E402
from surgcalib.data.synth import write_twin  # noqa: E402
from surgcalib.geometry import make_T, so3_exp  # noqa: E402
from surgcalib.instrument import PARTS, lnd_part_meshes, pose_from_paper, procedural  # noqa: E402
from surgcalib.kinematics import PSM, PaperPose  # noqa: E402
from surgcalib.render import PinholeCamera  # noqa: E402


def silhouette_table() -> list[str]:
    psm = PSM.classic_lnd()
    K = torch.tensor([[450.0, 0, 159.5], [0, 450.0, 127.5], [0, 0, 1]], dtype=torch.float64)
    cam = PinholeCamera(K, 320, 256)
    meshes = [lnd_part_meshes()[p] for p in PARTS]
    rows = ["| Gaussians | depth (mm) | IoU | edge offset (px) | render ms |", "|---|---|---|---|---|"]
    for n in (5000, 20000, 50000):
        model = procedural(n, seed=0)
        model.render(torch.eye(4).expand(4, 4, 4).clone(), cam)  # warm-up (numba compile)
        for z in (0.07, 0.10, 0.15):
            T = make_T(so3_exp(torch.tensor([0.3, 1.2, 0.2], dtype=torch.float64)), torch.tensor([0.0, 0.0, z], dtype=torch.float64))
            parts = pose_from_paper(psm, PaperPose(T, torch.tensor(0.5, dtype=torch.float64), torch.tensor(0.4, dtype=torch.float64),
                                                   torch.tensor(-0.3, dtype=torch.float64))).T_cam_parts
            t0 = time.perf_counter()
            out = model.render(parts.float(), cam, mode="silhouette")
            ms = 1000 * (time.perf_counter() - t0)
            truth = visible_parts(meshes, parts.numpy(), K.numpy(), 320, 256) >= 0
            sil = out.alpha.numpy() > 0.5
            contour = max(cv2.findContours(truth.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0], key=len)
            offset = (sil.sum() - truth.sum()) / cv2.arcLength(contour, True)
            iou = (sil & truth).sum() / (sil | truth).sum()
            rows.append(f"| {n} | {1000 * z:.0f} | {iou:.3f} | {offset:+.2f} | {ms:.0f} |")
            print(rows[-1], flush=True)
    return rows


def fit_table(frames: int, iters: int, work: Path) -> list[str]:
    write_twin(work / "twin", videos=[0], frames=frames, size=(320, 256), seed=0, noise="realistic", progress=True)
    gt = json.loads((work / "twin" / "000000" / "ground_truth.json").read_text())
    cal = Calibration.from_transforms({a: np.array(v["T_cam_base"]) for a, v in gt["arms"].items()}, method="truth")
    write_calibration(work / "true_cal.json", cal)
    app = load_commands()
    rows = ["| arm | poses | frames train/held-out | held-out L1 before (0-255) | after | train L1 after | fit s |",
            "|---|---|---|---|---|---|---|"]
    for arm in ("PSM1", "PSM3"):
        for poses in ("truth", "kinematics"):
            out = work / f"{arm}_{poses}.ply"
            args = ["model", "fit", str(work / "twin"), "--video", "0", "--arm", arm, "--out", str(out),
                    "--frames", f"0:{frames}:1", "--holdout", "4", "--size", "320x256", "--iters", str(iters),
                    "--batch", "2", "--poses", poses]
            if poses == "kinematics":
                args += ["--calibration", str(work / "true_cal.json")]
            t0 = time.perf_counter()
            res = CliRunner().invoke(app, args)
            secs = time.perf_counter() - t0
            if res.exit_code != 0:
                rows.append(f"| {arm} | {poses} | failed: {' '.join(res.output.split())[-200:]} | | | | |")
                continue
            rep = json.loads(out.with_suffix(".fit.json").read_text())
            rows.append(f"| {arm} | {poses} | {len(rep['frames_train'])}/{len(rep['frames_heldout'])} | "
                        f"{255 * rep['heldout_l1_before']:.1f} | {255 * rep['heldout_l1_after']:.1f} | "
                        f"{255 * rep['train_l1_after']:.1f} | {secs:.0f} |")
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "instrument" / "model.md")
    a = ap.parse_args()
    torch.set_num_threads(2)
    sil = silhouette_table()
    with tempfile.TemporaryDirectory() as tmp:
        fit = fit_table(a.frames, a.iters, Path(tmp))
    text = "\n".join([
        "# Instrument model benchmark", "",
        f"Command: `python benchmarks/instrument.py --frames {a.frames} --iters {a.iters}`  ",
        "Machine: 2-core CPU, no GPU (shared with other jobs: timings are noisy)  ",
        f"Date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC", "",
        "## Silhouette vs exact ray casting (procedural LND, 320x256, f = 450 px)", "",
        "IoU of rendered alpha > 0.5 against the ray-cast geometry; edge offset = (rendered - true area) /",
        "true perimeter. Gaussians are discs 0.7 x spacing wide, centred 0.5 sigma inside the surface.", "",
        *sil, "",
        "## Appearance fit on twin frames (`surgcalib model fit`, 320x256, SH degree 1)", "",
        "Masked L1 colour error (0-255) inside the instrument mask where the model covers it, on held-out",
        "frames (every 4th). 'before' is the untextured procedural model (flat default colours).",
        "'kinematics' poses are the reported (noisy) kinematics mapped by the twin's true T_cam_base.",
        "The error counts only pixels inside the mask that the posed model covers, so rows with different",
        "poses compare different pixel sets: compare before/after within a row. Render times in the first",
        "table were taken with the machine loaded by other jobs (load average ~10 on 2 cores).", "",
        *fit, "",
    ])
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = a.out.with_suffix(".tmp")
    tmp_out.write_text(text)
    os.replace(tmp_out, a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
