"""Do the masks fix the instrument's roll? A common roll of an arm's refined poses against the silhouettes.

Where a clip barely moves, the hand-eye rotation about the shaft rests on the estimated roll of each
frame, and a roll error that every frame shares turns straight into ``T_cam_base``. Per arm of each
``robustness.py`` cell given, this rebuilds the calibration's render-and-compare problem (its checkpoint,
its settings), turns every used frame's phase-2 shaft pose by the same angle about its own shaft axis
(the joints as refined), renders the left view and takes the mean soft mask IoU of the frames. Beside
each offset: its mean IoU gain over the refined poses and the gain's size in standard errors of block
means (:data:`BLOCK` consecutive frames). The twin's true shaft frames give the refined poses' roll
error (median over frames, deg, about the true shaft axis), so the table says whether the IoU's best
offset would have corrected it.

    python benchmarks/roll_scan.py --work W1 W2 ... --out PAGE.md [--stride 2]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from surgcalib.calib.checkpoint import checkpoint_path
from surgcalib.calib.config import CalibConfig
from surgcalib.calib.losses import mask_iou
from surgcalib.calib.observations import problem
from surgcalib.calib.pipeline import arm_context, default_model, right_view_inputs
from surgcalib.data import load_recording
from surgcalib.eval.ground_truth import GROUND_TRUTH_NAME
from surgcalib.io import read_json
from surgcalib.kinematics import PSM

from _twin import run_lines, true_shaft_frames, write_page  # beside this script
from robustness import ARMS  # beside this script

BLOCK = 5
"""Consecutive scanned frames per block of the gain's standard error."""
BATCH = 16
"""Frames rendered at once."""


def roll_z(deg: float) -> torch.Tensor:
    """``[4, 4]`` rotation by ``deg`` about z (a shaft frame's own axis)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    T = torch.eye(4, dtype=torch.float64)
    T[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    return T


def roll_error_deg(est: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """``[N]`` the roll of ``est`` against ``true`` shaft frames (deg, about the true shaft axis)."""
    z = true[:, :3, 2]
    x = est[:, :3, 0] - (est[:, :3, 0] * z).sum(1, keepdim=True) * z
    x = x / x.norm(dim=1, keepdim=True)
    return torch.rad2deg(torch.atan2((torch.cross(true[:, :3, 0], x, dim=1) * z).sum(1), (true[:, :3, 0] * x).sum(1)))


def arm_row(work: Path, case: str, arm: str, offsets: list[int], stride: int) -> dict | None:
    """The scan of one arm of one cell (module docstring), or None without its checkpoint."""
    twin, cell = work / "twins" / case, work / "cells" / case / "surgcalib"
    if not checkpoint_path(cell, arm).is_file():
        return None
    stored = torch.load(checkpoint_path(cell, arm), map_location="cpu", weights_only=False)
    cfg, st = CalibConfig().updated(stored["config"], "checkpoint"), stored["state"]
    rec = load_recording(twin, 0, size=(640, 512), undistort=True)
    stereo, _ = right_view_inputs(rec, cfg, (None, None), None, None)
    frames = np.asarray(stored["frames"])
    ctx = arm_context(rec, arm, frames, cfg, PSM.classic_lnd(), model=default_model(cfg), stereo=stereo)
    ctx.use_jaw_length(st.jaw_length)
    prob = problem(ctx, st)
    shaft = prob.shaft_poses(st.x).double()
    truth = read_json(twin / "000000" / GROUND_TRUTH_NAME, "ground truth")["arms"][arm]
    true = torch.as_tensor(true_shaft_frames(truth, PSM.classic_lnd())[frames[st.used]])
    err = float(roll_error_deg(shaft, true).median())
    x = st.x.clone()
    x[:, :6] = 0.0  # the refined pose is the new start; the joints keep their refinement
    idx = torch.arange(0, len(x), stride)
    start = prob.obs.T_init
    iou = {}
    with torch.no_grad():
        for d in offsets:
            prob.obs.T_init = (shaft @ roll_z(d)).to(start.dtype)
            iou[d] = torch.cat([mask_iou(prob.render(b, x[b]).alpha, prob.obs.mask[b], prob.obs.valid[b])
                                for b in idx.split(BATCH)]).numpy()
    prob.obs.T_init = start
    rec.close()
    row = {"cell": f"{work.name}/{case}", "arm": arm, "frames": len(idx), "roll_error_deg": err, "scan": {}}
    for d in offsets:
        gain = iou[d] - iou[0]
        blocks = np.array([b.mean() for b in np.array_split(gain, max(len(gain) // BLOCK, 1))])
        se = blocks.std(ddof=1) / np.sqrt(len(blocks)) if len(blocks) > 2 else np.inf
        row["scan"][d] = {"iou": float(iou[d].mean()), "gain": float(gain.mean()),
                          "z": float(gain.mean() / se) if se > 0 else 0.0}
    best = max(offsets, key=lambda d: row["scan"][d]["iou"])
    row.update(best=best, error_after_deg=err + best)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", nargs="+", type=Path, required=True, help="robustness.py --work folders")
    ap.add_argument("--offsets", default="-40:41:10", help="start:stop:step of the common roll (deg)")
    ap.add_argument("--stride", type=int, default=2, help="scan every STRIDE-th used frame")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    argv = list(sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    offsets = list(range(*map(int, args.offsets.split(":"))))
    if 0 not in offsets:
        offsets.append(0)
    torch.set_num_threads(2)
    rows = [r for w in args.work for case in sorted(p.name for p in (w / "cells").iterdir()) for arm in ARMS
            if (r := arm_row(w, case, arm, offsets, args.stride)) is not None]
    lines = ["# Do the masks fix the roll? A common roll of the refined poses against the silhouettes", "",
             *run_lines("roll_scan.py", argv, time.perf_counter() - t0),
             ("- Per arm: the refined (phase 2) poses' roll error against the twin's truth (median over frames), "
              "the offset of the best mean mask IoU, its IoU gain and the gain in standard errors of "
              f"{BLOCK}-frame block means, the roll error after that offset, and the largest z of any other "
              "offset. See the module docstring."), "",
             ("| cell | arm | frames scanned | roll error deg | best offset deg | IoU gain | z | error after deg | "
              "largest z elsewhere (offset) |"), "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["scan"][r["best"]]
        other = max((d for d in offsets if d not in (0, r["best"])), key=lambda d: r["scan"][d]["z"])
        lines.append(f"| {r['cell']} | {r['arm']} | {r['frames']} | {r['roll_error_deg']:+.1f} | {r['best']:+d} | "
                     f"{s['gain']:+.4f} | {s['z']:.1f} | {r['error_after_deg']:+.1f} | "
                     f"{r['scan'][other]['z']:.1f} ({other:+d}) |")
    write_page(args.out, lines, rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
