"""Evaluation-protocol benchmark on twin recordings: what the paper's metrics say about a perfect answer.

Writes a realistic twin session, then evaluates (with :func:`surgcalib.eval.compare`) the twin's own
nominal ``T_cam_base`` and the oracle transform, so the numbers a calibration is judged by can be read
against (a) label/triangulation noise, (b) the floor no rigid transform beats, (c) how far the nominal
transform is from the oracle once constant joint offsets are absorbed. Results:
``benchmarks/results/eval_twin/protocol.md`` (the comparison table and the per-video report).

    nice python benchmarks/eval_twin.py                        # 2 videos x 80 frames at 640x512
    python benchmarks/eval_twin.py --frames 30 --out -
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "eval_twin" / "protocol.md"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=2)
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--size", default="640x512")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", default="realistic")
    ap.add_argument("--out", default=str(RESULTS), help="results file, or - for stdout only")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from surgcalib.data import Calibration
    from surgcalib.data.synth import write_twin
    from surgcalib.eval import compare, format_comparison, metrics_markdown

    w, h = (int(v) for v in args.size.split("x"))
    videos = list(range(args.videos))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "twin"
        t0 = time.perf_counter()
        write_twin(root, videos=videos, frames=args.frames, size=(w, h), seed=args.seed, noise=args.noise,
                   progress=False)
        t_synth = time.perf_counter() - t0
        gt = json.loads((root / "000000" / "ground_truth.json").read_text())
        nominal = Calibration.from_transforms({a: np.array(e["T_cam_base"]) for a, e in gt["arms"].items()},
                                              method="twin nominal")
        t0 = time.perf_counter()
        first = compare(root, {"twin nominal": nominal}, videos, None, size=(640, 512), plots=False, progress=False)
        oracle = Calibration.from_transforms(
            {a: np.array(first["twin nominal"].metrics["oracle"][a]["T_cam_base"]) for a in gt["arms"]},
            method="oracle")
        res = compare(root, {"twin nominal": nominal, "oracle": oracle}, videos, None, size=(640, 512),
                      plots=False, progress=False)
        t_eval = time.perf_counter() - t0
    text = "\n".join([
        "# The evaluation protocol on twin recordings", "",
        f"Command: `python benchmarks/eval_twin.py --videos {args.videos} --frames {args.frames} --size {args.size} "
        f"--seed {args.seed} --noise {args.noise}` (evaluated at 640x512).", "",
        f"Machine: 2-core CPU, no GPU ({platform.machine()}), shared with other jobs; "
        f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC. Twin writing {t_synth:.0f} s, evaluation {t_eval:.1f} s.",
        "", "`twin nominal` is the twin's true hand-eye transform; `oracle` the best rigid transform given the truth "
        "(what no calibration can beat). Their difference is what constant joint offsets do; their errors vs the "
        "labels are the noise floor of the protocol itself.", "",
        format_comparison(res), "", "## Per-video report (twin nominal)", "",
        metrics_markdown(res["twin nominal"].metrics).split("\n", 2)[2],
    ])
    print(text)
    if args.out != "-":
        tmpf = Path(args.out).with_suffix(".tmp")
        tmpf.write_text(text + "\n")
        tmpf.replace(args.out)


if __name__ == "__main__":
    main()
