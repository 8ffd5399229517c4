"""Digital-twin benchmark: how fast ``surgcalib synth`` writes recordings, and where the time goes.

For each size it times the session set-up (camera rays through the distortion model, the tissue, its
shading) and writing one video of ``--frames`` stereo frames end to end (ray casting, shading, blur,
noise, labels with occlusion rays, masks, mp4 encoding, YAML/JSON), then reports seconds per stereo
pair, plus the per-stage split measured on the same frames. numba compile time is excluded (warm-up).

    nice python benchmarks/synth.py                  # 640x512 and 1400x986 -> benchmarks/results/synth/twin.md
    python benchmarks/synth.py --sizes 320x256 --frames 10 --out -
    python benchmarks/synth.py --demo                # also the demo's 2 videos x 150 frames at 640x512
    python benchmarks/synth.py --difficulty          # only the "how hard is the twin" section

The difficulty section measures, per noise level on 300-frame videos (seed 0, videos 0-1): the tip error
of the reported kinematics under the twin's own T_cam_base, what remains after the best rigid transform
fitted on the true end-effector positions (the oracle floor no rigid calibration can beat), and how
often the labels exist (visible, not null) and are swapped.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from surgcalib.geometry.registration import kabsch_umeyama
from surgcalib.io import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results" / "synth" / "twin.md"


def stage_split(size: tuple[int, int], frames: int) -> dict[str, float]:
    """Mean seconds per stereo pair of ray casting + shading, finishing, and label visibility rays."""
    from surgcalib.data.synth.labels import OCCLUSION_TOL
    from surgcalib.data.synth.scene import ArmState, finish
    from surgcalib.data.synth.writer import make_session, simulate_video

    s = make_session(0, size)
    tr = simulate_video(s, 0, frames)
    rng = np.random.default_rng(0)
    t = {"render (ray cast + shade)": 0.0, "finish (blur, noise, tone)": 0.0, "label occlusion rays": 0.0}
    for n in range(frames):
        for side in ("left", "right"):
            st = [ArmState(label=s.arms[a].label, parts=tr[a].parts[n], keypoints=tr[a].keypoints[n],
                           shaft_length=float(tr[a].shaft_len[n])) for a in s.arms]
            t0 = time.perf_counter()
            v = s.scene.render(st, side)
            t1 = time.perf_counter()
            finish(v, s.scene.grids[side], st, side, s.imperfections, rng, size[0] / 640)
            t2 = time.perf_counter()
            for i in range(len(st)):
                s.scene.visible(st, i, side, OCCLUSION_TOL)
            t3 = time.perf_counter()
            t["render (ray cast + shade)"] += t1 - t0
            t["finish (blur, noise, tone)"] += t2 - t1
            t["label occlusion rays"] += t3 - t2
    return {k: v / frames for k, v in t.items()}


def difficulty(levels=("none", "realistic", "severe"), frames: int = 300, size=(160, 128)) -> list[str]:
    """Markdown rows: kinematic error and label statistics of twin recordings (module docstring)."""
    import json

    import torch
    import yaml

    from surgcalib.data.synth import write_twin
    from surgcalib.kinematics import PSM

    psm = PSM.classic_lnd()
    rows = []
    for level in levels:
        with tempfile.TemporaryDirectory() as tmp:
            write_twin(tmp, videos=[0, 1], frames=frames, size=size, seed=0, noise=level, progress=False)
            for arm in ("PSM1", "PSM3"):
                src_all, dst_all, tips_rep, tips_true, labelled, swapped, n_lab = [], [], [], [], 0, 0, 0
                for v in ("000000", "000001"):
                    f = Path(tmp) / v
                    gt = json.loads((f / "ground_truth.json").read_text())
                    cp = yaml.safe_load(open(f / "api_cp_data.yaml"))
                    jp = yaml.safe_load(open(f / "api_jp_data.yaml"))
                    gr = yaml.safe_load(open(f / "gripper_angle.yaml"))
                    a = gt["arms"][arm]
                    q = torch.tensor([jp[str(n)][arm] for n in range(frames)], dtype=torch.float64)
                    jaw = torch.tensor([gr[arm][0]] + gr[arm], dtype=torch.float64)
                    T_ref_rcm = np.array(a["T_ref_rcm"])
                    tips = psm.forward(q, jaw).tips.numpy() @ T_ref_rcm[:3, :3].T + T_ref_rcm[:3, 3]
                    src_all.append(np.array([cp[str(n)][arm]["t"] for n in range(frames)]))
                    dst_all.append(np.array(a["frames"]["T_cam_tip"])[:, :3, 3])
                    tips_rep.append(tips)
                    tips_true.append(np.array(a["frames"]["keypoints_cam"])[:, 3:5])
                    lab = yaml.safe_load(open(f / "keypoints_left.yaml"))
                    off = 0 if arm == "PSM1" else 7
                    for n in range(frames):
                        for k in range(1, 6):
                            n_lab += 1
                            labelled += lab[n].get(k + off) is not None
                    swapped += sum(arm in s["arms"] for s in gt["labels"]["swapped_left"])
                    T_cam_base = np.array(a["T_cam_base"])
                src, dst = np.concatenate(src_all), np.concatenate(dst_all)
                tr, tt = np.concatenate(tips_rep), np.concatenate(tips_true)
                nominal = np.linalg.norm(tr @ T_cam_base[:3, :3].T + T_cam_base[:3, 3] - tt, axis=-1).mean()
                fit = kabsch_umeyama(src, dst)
                R, t = fit.R, fit.t
                ee = np.linalg.norm(src @ R.T + t - dst, axis=1).mean()
                tip = np.linalg.norm(tr @ R.T + t - tt, axis=-1)
                rows.append(f"| {level} | {arm} | {1e3 * nominal:.2f} | {1e3 * ee:.2f} | {1e3 * tip.mean():.2f} | "
                            f"{1e3 * np.percentile(tip, 95):.2f} | {labelled / n_lab:.3f} | "
                            f"{swapped / (2 * frames):.3f} |")
    return rows


def _write_section(path: Path, name: str, body: str) -> None:
    """Replace (or add) the section between ``<!-- name -->`` markers of ``path``, atomically."""
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    text = path.read_text() if path.exists() else "# Digital twin (`surgcalib synth`) benchmarks\n"
    block = f"{start}\n{body.rstrip()}\n{end}"
    if start in text and end in text:
        text = text[:text.index(start)] + block + text[text.index(end) + len(end):]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    atomic_write_text(path, text)


def run(size: tuple[int, int], frames: int, videos: int = 1, threads: int = 1) -> dict[str, float]:
    from surgcalib.data.synth import write_twin
    from surgcalib.data.synth.writer import make_session

    with tempfile.TemporaryDirectory() as tmp:
        write_twin(tmp, videos=[0], frames=2, size=size, progress=False)  # warm-up (numba, imports)
        t0 = time.perf_counter()
        make_session(0, size)
        t_session = time.perf_counter() - t0
        t0, c0 = time.perf_counter(), time.process_time()
        write_twin(tmp, videos=range(videos), frames=frames, size=size, progress=False, threads=threads)
        t_total, c_total = time.perf_counter() - t0, time.process_time() - c0
    per = (t_total - t_session) / (frames * videos)
    return {"session_s": t_session, "total_s": t_total, "per_pair_s": per, "cpu_per_pair_s": c_total / (frames * videos)}


def main() -> None:
    args = _parser().parse_args()
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    if args.difficulty:
        load0 = os.getloadavg()[0]
        _emit(args.out, "difficulty", _difficulty_page(difficulty(), load0))
        return
    load0 = os.getloadavg()[0]
    rows, splits = _speed_rows(args)
    _emit(args.out, "speed", _speed_page(args, rows, splits, load0, os.getloadavg()[0]))


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="640x512,1400x986")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--demo", action="store_true", help="also time 2 videos x 150 frames at 640x512")
    ap.add_argument("--difficulty", action="store_true", help="only measure how hard the twin is")
    ap.add_argument("--out", default=str(RESULTS), help="results file, or - for stdout")
    return ap


def _emit(out: str, section: str, text: str) -> None:
    """``text`` printed (``out`` = ``-``) or written as ``section`` of the results file ``out``."""
    if out == "-":
        print(text)
        return
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_section(path, section, text)
    print(f"wrote {path}")


def _difficulty_page(rows: list[str], load0: float) -> str:
    """The section on how hard the twin is, from :func:`difficulty`'s rows."""
    return "\n".join([
        "## How hard the twin is (seed 0, videos 0-1, 300 frames each, 160x128)", "",
        "- Command: `nice python benchmarks/synth.py --difficulty`; "
        f"date {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}; 2-core CPU, no GPU.",
        "- *nominal*: mean 3D jaw-tip error of FK(reported joints) mapped by the twin's own T_cam_base, vs the "
        "true tips. *oracle*: after the best rigid transform fitted on the true end-effector origins of both "
        "videos (Kabsch), the end-effector (ee) and tip errors that no rigid calibration can remove. "
        "*labelled*: share of ids 1-5 (8-12) not null in the left labels; *swapped*: share of frames with "
        "the left-camera tips swapped.", "",
        "| noise | arm | nominal tip (mm) | oracle ee (mm) | oracle tip mean (mm) | oracle tip p95 (mm) | "
        "labelled | swapped |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"(load average {load0:.1f} during the run; the figures do not depend on it.)",
    ])


def _speed_rows(args: argparse.Namespace) -> tuple[list[tuple], list[tuple]]:
    """``(rows, splits)``: the generation times per size and thread count (and the demo's), and the
    per-stage split per size."""
    sizes = [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",")]
    rows, splits = [], []
    for size in sizes:
        for threads in (1, 2):
            r = run(size, args.frames, threads=threads)
            rows.append((f"{size[0]}x{size[1]}", f"1 x {args.frames}", threads, r))
            print(rows[-1], flush=True)
        splits.append((size, stage_split(size, min(args.frames, 10))))
    if args.demo:
        r = run((640, 512), 150, videos=2, threads=2)
        rows.append(("640x512", "2 x 150 (demo)", 2, r))
        print(rows[-1], flush=True)
    return rows, splits


def _speed_page(args: argparse.Namespace, rows: list[tuple], splits: list[tuple], load0: float, load1: float) -> str:
    """The generation-speed section."""
    lines = [
        "## Generation speed",
        "",
        f"- Command: `nice python benchmarks/synth.py --sizes {args.sizes} --frames {args.frames}"
        f"{' --demo' if args.demo else ''}`",
        f"- Machine: 2-core CPU, no GPU ({platform.processor() or platform.machine()}); load average "
        f"{load0:.1f} at start, {load1:.1f} at end (the machine is shared: with load above 2 the figures "
        "are pessimistic; the CPU column, process CPU time incl. the session, is less sensitive to it). *threads*: write_twin's `threads` (2 renders the two cameras concurrently; "
        "the default on a 2-core machine).",
        f"- Date: {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        "- One stereo pair = both camera images rendered, finished and encoded, both masks, labels with "
        "occlusion rays, and its share of the YAML/JSON files. Session = camera rays, tissue, shading "
        "(once per run, shared by all videos).",
        "",
        "| size | videos x frames | threads | session set-up (s) | total (s) | per stereo pair, wall (s) | "
        "per stereo pair, CPU (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for size, vf, th, r in rows:
        lines.append(f"| {size} | {vf} | {th} | {r['session_s']:.2f} | {r['total_s']:.1f} | {r['per_pair_s']:.3f} | "
                     f"{r.get('cpu_per_pair_s', float('nan')):.3f} |")
    lines += ["", "Per-stage split (s per stereo pair, one thread, mean over up to 10 frames):", "",
              "| size | " + " | ".join(splits[0][1]) + " |", "|---|" + "---|" * len(splits[0][1])]
    for size, sp in splits:
        lines.append(f"| {size[0]}x{size[1]} | " + " | ".join(f"{v:.3f}" for v in sp.values()) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
