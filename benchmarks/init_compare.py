"""Initialisation benchmark (issue 7): per-frame EPnP vs one global PnP over all frames vs the global
fit's kinematic prior refined per frame, on twin recordings with realistic kinematic error.

For each seed and arm, on every ``--stride``-th frame of video 0 (the calibration video):

- (a) ``pnp-kabsch``: :func:`surgcalib.calib.pnp.pnp_init` per frame, then
  :func:`surgcalib.calib.handeye.fit_hand_eye` on its jaw pivots (the pipeline's keypoint baseline);
- (b) ``global``: :func:`surgcalib.calib.global_pnp.global_pnp` alone (its ``T_cam_ref`` is the
  hand-eye estimate; its per-frame poses are the kinematic prior);
- (c) ``global+refine+kabsch``: :func:`~surgcalib.calib.prior.init_from_prior` then the same
  hand-eye fit;
- (d) ``kinematic_init``: :func:`~surgcalib.calib.kinematic_init.kinematic_init` (c, then rounds of
  hand-eye fit and refinement from that fit's prior);
- (e) ``truth+kabsch``: the same hand-eye fit on the twin's true jaw pivots of the same frames: the floor
  of any initialisation on these frames (the kinematic error is not rigid).

Reported: the fraction of frames each gives a pose for, the per-frame ``T_cam_shaft`` error against the
twin's truth (``ground_truth.json``: true joints and ``T_cam_tip``), and, through
:func:`surgcalib.eval.evaluate.compare` on video 1, ``T_cam_base`` vs the oracle and the mean 3D tip
error against the twin's true tips. Writes ``benchmarks/results/init_compare/pnp_methods.md`` (and a JSON beside).

``python benchmarks/init_compare.py --seeds 0,1,2 --frames 150 --stride 5 --work /tmp/initcmp``
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from surgcalib.calib.config import CalibConfig, InitConfig
from surgcalib.calib.global_pnp import global_pnp
from surgcalib.calib.handeye import fit_hand_eye
from surgcalib.calib.kinematic_init import jaw_pivots, kinematic_init
from surgcalib.calib.pnp import pnp_init
from surgcalib.calib.prior import init_from_prior
from surgcalib.calib.pipeline import arm_inputs
from surgcalib.data import load_recording
from surgcalib.data.calibration_file import Calibration
from surgcalib.data.synth import write_twin
from surgcalib.errors import DataError
from surgcalib.eval.evaluate import compare
from surgcalib.geometry.se3 import rotation_angle
from surgcalib.kinematics import PSM

METHODS = ("pnp-kabsch", "global", "global+refine+kabsch", "kinematic_init", "truth+kabsch")


def true_shaft_poses(root: Path, video: int, arm: str, psm: PSM) -> tuple[np.ndarray, np.ndarray]:
    """True ``T_cam_shaft`` ``[N, 4, 4]`` per image frame (``T_cam_tip · T_tip_rcm(q) · T_rcm_shaft(q)``)
    and the true jaw pivots ``[N, 3]`` (``T_cam_tip`` origins)."""
    gt = json.loads((root / f"{video:06d}" / "ground_truth.json").read_text())["arms"][arm]["frames"]
    q = torch.as_tensor(np.asarray(gt["joints"], dtype=np.float64))
    pose = psm.forward(q, torch.as_tensor(np.asarray(gt["jaw"], dtype=np.float64)))
    T_cam_tip = np.asarray(gt["T_cam_tip"], dtype=np.float64)
    return T_cam_tip @ np.linalg.inv(pose.T_rcm_tip.numpy()) @ pose.parts[:, 0].numpy(), T_cam_tip[:, :3, 3]


def pose_errors(T: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (deg) and translation (mm) errors ``[N]`` (NaN where ``T`` is NaN)."""
    angle = np.degrees(rotation_angle(T_true[:, :3, :3], T[:, :3, :3]))
    return angle, np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=1) * 1e3


def _stats(ok: np.ndarray, T: np.ndarray, T_true: np.ndarray) -> dict:
    r, t = pose_errors(T, T_true)
    r, t = r[ok], t[ok]
    med = lambda a: float(np.median(a)) if len(a) else None  # noqa: E731
    p90 = lambda a: float(np.percentile(a, 90)) if len(a) else None  # noqa: E731
    return {"usable": float(ok.mean()), "n_usable": int(ok.sum()), "rot_med_deg": med(r), "rot_p90_deg": p90(r),
            "trans_med_mm": med(t), "trans_p90_mm": p90(t)}


def run_arm(rec, root: Path, arm: str, frames: np.ndarray, cfg: CalibConfig, psm: PSM) -> tuple[dict, dict]:
    inp = arm_inputs(rec, arm)
    frames = frames[inp.valid[frames]]
    J, cp, kp = inp.joints[frames], inp.cp[frames], inp.kp[frames]
    jaw = None if inp.jaw is None else inp.jaw[frames]
    K = np.asarray(rec.camera.K_left, dtype=np.float64)
    T_true, piv_true = true_shaft_poses(root, rec_video(rec), arm, psm)
    T_true, piv_true = T_true[frames], piv_true[frames]
    p_base = cp[:, :3, 3]
    res: dict[str, dict] = {}
    Ts: dict[str, np.ndarray] = {}
    n_labels = np.isfinite(kp).all(-1).sum(1)
    info = {"frames": int(len(frames)), "frames_ge4_labels": int((n_labels >= 4).sum()),
            "frames_ge3_labels": int((n_labels >= 3).sum())}
    t0 = time.perf_counter()
    a = pnp_init(psm, J, jaw, kp, K, cfg.init, seed=cfg.seed)
    res["pnp-kabsch"] = _stats(a.ok, a.T_cam_shaft, T_true)
    try:
        fit = fit_hand_eye(p_base, jaw_pivots(psm, a), candidates=a.ok, mad_k=cfg.handeye.mad_k)
        Ts["pnp-kabsch"] = fit.T_cam_base
        res["pnp-kabsch"]["well_posed"] = fit.well_posed
    except DataError as exc:
        res["pnp-kabsch"]["failed"] = str(exc)
    res["pnp-kabsch"]["seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    glob = global_pnp(psm, cp, J, jaw, kp, K, cfg.init, seed=cfg.seed)
    Ts["global"] = glob.T_cam_ref
    t_glob = time.perf_counter() - t0
    t0 = time.perf_counter()
    cr = init_from_prior(psm, glob.T_cam_ref, cp, J, jaw, kp, K, cfg.init)
    c = cr.init
    t_ref = time.perf_counter() - t0
    prior_ok = np.isfinite(cr.T_prior).all((1, 2))
    res["global"] = {**_stats(prior_ok, cr.T_prior, T_true), "seconds": t_glob, "rms_px": glob.rms_px,
                     "inliers": f"{glob.n_inliers}/{glob.n_points}"}
    res["global+refine+kabsch"] = {**_stats(c.ok, c.T_cam_shaft, T_true), "refined": int(cr.refined.sum())}
    fit = fit_hand_eye(p_base, jaw_pivots(psm, c), candidates=c.ok, mad_k=cfg.handeye.mad_k)
    Ts["global+refine+kabsch"] = fit.T_cam_base
    res["global+refine+kabsch"]["well_posed"] = fit.well_posed
    res["global+refine+kabsch"]["seconds"] = t_glob + t_ref
    t0 = time.perf_counter()
    d = kinematic_init(psm, cp, J, jaw, kp, K, cfg.init, seed=cfg.seed)
    Ts["kinematic_init"] = d.T_cam_ref
    res["kinematic_init"] = {**_stats(d.init.ok, d.init.T_cam_shaft, T_true), "refined": int(d.refined.sum()),
                             "rounds": d.rounds, "well_posed": d.fit is not None and d.fit.well_posed,
                             "seconds": time.perf_counter() - t0}
    fit = fit_hand_eye(p_base, piv_true, mad_k=cfg.handeye.mad_k)
    Ts["truth+kabsch"] = fit.T_cam_base
    res["truth+kabsch"] = {**_stats(np.ones(len(frames), bool), T_true, T_true)}
    return {"info": info, "methods": res}, Ts


def rec_video(rec) -> int:
    return int(Path(rec.folder).name)


def run_seed(seed: int, args, work: Path, psm: PSM) -> dict:
    root = work / f"twin_seed{seed}"
    if not (root / "000001" / "ground_truth.json").is_file():
        write_twin(root, videos=range(2), frames=args.frames, size=(640, 512), seed=seed, noise=args.noise,
                   progress=False, threads=1)
    rec = load_recording(root, 0, size=(640, 512), undistort=True)
    frames = np.arange(0, rec.n_frames, args.stride)
    cfg = CalibConfig(method="pnp-kabsch", seed=seed)
    out: dict = {"arms": {}}
    per_method: dict[str, dict[str, np.ndarray]] = {m: {} for m in METHODS}
    for arm in rec.arms:
        out["arms"][arm], Ts = run_arm(rec, root, arm, frames, cfg, psm)
        for m, T in Ts.items():
            per_method[m][arm] = T
    cals = {m: Calibration.from_transforms(T, method=m) for m, T in per_method.items() if T}
    evs = compare(root, cals, videos=[1], out=None, plots=False, progress=False)
    for m, ev in evs.items():
        met = ev.metrics
        for arm in met["T_error"]:
            r = out["arms"][arm]["methods"][m]
            r["T_rot_deg"] = met["T_error"][arm]["rotation_deg"]
            r["T_trans_mm"] = met["T_error"][arm]["translation_mm_at_centroid"]
            r["tip3d_true_mm"] = met[arm]["overall"]["tip_3d_true_mm_mean"]
            out["arms"][arm].setdefault("oracle_tip3d_true_mm", met["oracle"][arm]["overall"]["tip_3d_true_mm_mean"])
    return out


def _f(x, d=2) -> str:
    return "-" if x is None else f"{x:.{d}f}"


def markdown(results: dict, args, cmd: str, wall: float) -> str:
    lines = [
        "# Initialisation benchmark (issue 7): per-frame EPnP vs global PnP vs global + per-frame refinement",
        "",
        f"- Command: `{cmd}`",
        f"- Machine: 2-core CPU shared with other jobs, no GPU; date {dt.date.today().isoformat()}; "
        f"wall time {wall / 60:.1f} min (twin writing excluded when the twins existed)",
        f"- Twin: 2 videos x {args.frames} frames at 640x512, noise `{args.noise}`; initialise on every "
        f"{args.stride}th frame of video 0 with the twin's labels; evaluate the resulting T_cam_base on video 1 "
        "(`surgcalib.eval.compare`).",
        "- Methods: **pnp-kabsch** = `pnp_init` (per-frame EPnP-RANSAC) + `fit_hand_eye`; **global** = "
        "`global_pnp` alone (T_cam_ref is the hand-eye estimate; per-frame poses = `kinematic_prior`); "
        "**global+refine+kabsch** = `init_from_prior` (prior refined per frame, gated) + `fit_hand_eye`; "
        "**kinematic_init** = `kinematic_init` (the former, then rounds of hand-eye fit and refinement from "
        "that fit's prior; default settings); **truth+kabsch** = `fit_hand_eye` on the twin's true jaw pivots of "
        "the same frames (what a perfect per-frame pose would give: the kinematic error is not rigid).",
        "- Twins: `write_twin(ROOT, videos=range(2), frames=FRAMES, size=(640, 512), seed=S, noise=NOISE)` "
        "(= `surgcalib synth ROOT --videos 0-1 --frames FRAMES --size 640x512 --seed S`), written when missing.",
        "- usable = frames with a pose / frames tried; per-frame errors of T_cam_shaft vs the twin's true shaft "
        "pose over the usable frames (median, p90); T_cam_base error vs the oracle transform (t at the workspace "
        "centroid); tip 3D = mean error of the predicted tips vs the twin's true tips on video 1 (oracle floor "
        "beside it).",
        "",
        "| seed | arm | frames (>=4 / >=3 labels) | method | usable | rot med / p90 deg | trans med / p90 mm | "
        "T_cam_base R deg | T_cam_base t mm | tip 3D mm (oracle) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for seed, res in results.items():
        for arm, a in res["arms"].items():
            info = a["info"]
            for m in METHODS:
                r = a["methods"][m]
                fr = f"{info['frames']} ({info['frames_ge4_labels']} / {info['frames_ge3_labels']})"
                extra = " (fit failed)" if "failed" in r else ""
                lines.append(
                    f"| {seed} | {arm} | {fr} | {m}{extra} | {r['usable']:.2f} | {_f(r['rot_med_deg'])} / "
                    f"{_f(r['rot_p90_deg'])} | {_f(r['trans_med_mm'])} / {_f(r['trans_p90_mm'])} | "
                    f"{_f(r.get('T_rot_deg'))} | {_f(r.get('T_trans_mm'))} | {_f(r.get('tip3d_true_mm'))} "
                    f"({_f(a.get('oracle_tip3d_true_mm'))}) |")
    lines += ["", "## Summary over seeds (mean of the per-seed values; '-' where a fit failed)", "",
              "| arm | method | usable | rot med deg | trans med mm | T_cam_base R deg | T_cam_base t mm | tip 3D mm |",
              "|---|---|---|---|---|---|---|---|"]
    arms = sorted({a for r in results.values() for a in r["arms"]})
    for arm in arms:
        for m in METHODS:
            rows = [r["arms"][arm]["methods"][m] for r in results.values() if arm in r["arms"]]

            def mean(k, rows=rows):
                v = [r[k] for r in rows if r.get(k) is not None]
                return float(np.mean(v)) if len(v) == len(rows) and v else None
            lines.append(f"| {arm} | {m} | {_f(mean('usable'))} | {_f(mean('rot_med_deg'))} | "
                         f"{_f(mean('trans_med_mm'))} | {_f(mean('T_rot_deg'))} | {_f(mean('T_trans_mm'))} | "
                         f"{_f(mean('tip3d_true_mm'))} |")
    return "\n".join(lines) + "\n"


_INS = {"insertion": True, "insertion_min_frames": 1}
GRID = {
    "prior 5 mm": {"prior_trans_mm": 5.0},
    "prior 5 mm + insertion": {"prior_trans_mm": 5.0, **_INS},
    "prior 10 mm": {"prior_trans_mm": 10.0},
    "prior 10 mm + insertion": {"prior_trans_mm": 10.0, **_INS},
    "prior 20 mm": {"prior_trans_mm": 20.0},
    "prior 20 mm + insertion": {"prior_trans_mm": 20.0, **_INS},
    "prior 5 mm + insertion, rounds to 0.02 mm": {"prior_trans_mm": 5.0, **_INS, "rounds": 40,
                                                  "round_tol_mm": 0.02, "round_tol_deg": 0.01},
    "prior 5 mm, rounds to 0.02 mm": {"prior_trans_mm": 5.0, "insertion": False, "rounds": 40,
                                      "round_tol_mm": 0.02, "round_tol_deg": 0.01},
}
"""Settings of :func:`kinematic_init` compared by ``--grid`` (fields of :class:`InitConfig`; the rest default,
except the insertion correction, off unless named)."""


def run_grid(args, work: Path, psm: PSM) -> tuple[list[str], dict]:
    """``--grid``: kinematic init + Kabsch of every GRID setting on many evaluation-only twins.

    Per seed: ``write_twin(work/twin_seed{s}, videos=range(5), frames=FRAMES, fps=FPS, images=False)``
    (labels + kinematics + truth are all the init reads); calibrate on every ``--stride``-th frame of
    video 0; T_cam_base error against the oracle of videos 1-4 (rotation, translation at the
    centroid); the depth error (along the viewing ray) of the per-frame jaw pivots against the truth:
    mean (bias) and standard deviation. No rendering: the render-and-compare phases move these by
    little (benchmarks/results/calib/), so this ranks the settings on many more seeds than the
    pipeline benchmark can afford.
    """
    seeds = _seeds(args.seeds)
    grid = {k: v for k, v in GRID.items() if not args.settings or k in args.settings.split(";")}
    rows: dict[str, list] = {k: [] for k in grid}
    rows["own floor (true pivots)"] = []
    for s in tqdm(seeds, desc="seeds"):
        root = work / f"twin_seed{s}_{args.frames}f_{args.fps:g}fps_ev"
        if not (root / "000004" / "ground_truth.json").is_file():
            write_twin(root, videos=range(5), frames=args.frames, size=(640, 512), seed=s, noise=args.noise,
                       fps=args.fps, images=False, progress=False)
        _seed_rows(root, s, args.stride, grid, psm, rows)
    return _grid_table(rows, args.per_seed), rows


def _seed_rows(root: Path, s: int, stride: int, grid: dict, psm: PSM, rows: dict[str, list]) -> None:
    """Add to ``rows`` each arm's errors on the twin of seed ``s`` at ``root``: the own floor, then every
    setting of ``grid``."""
    from surgcalib.eval.ground_truth import load_truth
    from surgcalib.eval.oracle import fit_oracle, transform_error
    from surgcalib.geometry.registration import kabsch_umeyama

    rec0 = load_recording(root, 0, size=(640, 512), undistort=True)
    t0 = load_truth(rec0)
    recs = [load_recording(root, v, size=(640, 512)) for v in range(1, 5)]
    truths = [load_truth(r) for r in recs]
    fr = np.arange(0, rec0.n_frames, stride)
    for arm in rec0.arms:
        orc = fit_oracle(np.concatenate([r.cp[arm][r.valid[arm], :3, 3] for r in recs]),
                         np.concatenate([t.ee[arm][r.valid[arm]] for r, t in zip(recs, truths)]))
        inp = arm_inputs(rec0, arm)
        use = fr[inp.valid[fr]]
        true_piv = t0.ee[arm][use]
        ray = true_piv / np.linalg.norm(true_piv, axis=1, keepdims=True)
        te = transform_error(kabsch_umeyama(inp.cp[use][:, :3, 3], true_piv).T, orc)
        rows["own floor (true pivots)"].append({"seed": s, "arm": arm, "rot_deg": te.rotation_deg,
                                                 "trans_mm": te.translation_mm, "depth_bias_mm": 0.0,
                                                 "depth_sd_mm": 0.0})
        for name, kw in grid.items():
            try:
                d = kinematic_init(psm, inp.cp[use], inp.joints[use], None if inp.jaw is None else inp.jaw[use],
                                   inp.kp[use], rec0.camera.K_left, InitConfig(**{"insertion": False, **kw}),
                                   seed=s)
            except DataError as exc:
                rows[name].append({"seed": s, "arm": arm, "failed": str(exc)})
                continue
            piv = jaw_pivots(psm, d.init)
            ok = np.isfinite(piv).all(1)
            depth = ((piv - true_piv) * ray).sum(1)[ok] * 1e3
            te = transform_error(fit_hand_eye(inp.cp[use][:, :3, 3], piv).T_cam_base, orc)
            rows[name].append({"seed": s, "arm": arm, "rot_deg": te.rotation_deg, "trans_mm": te.translation_mm,
                               "depth_bias_mm": float(depth.mean()), "depth_sd_mm": float(depth.std()),
                               "insertion_mm": d.insertion.offset_m * 1e3,
                               "insertion_reason": d.insertion.reason, "rounds": d.rounds,
                               "last_round_mm": d.history[-1][1] if d.history else None})


def _grid_table(rows: dict[str, list], per_seed: bool) -> list[str]:
    """The summary table per setting (and, with ``per_seed``, a row per seed and arm)."""
    lines = ["| setting | arm-seeds | R err deg mean / median / max | t err mm mean / median / max | "
             "share with t <= 1 mm | mean abs depth bias mm | depth sd mm |", "|---" * 7 + "|"]
    for name, rs in rows.items():
        good = [r for r in rs if "failed" not in r]
        R = np.array([r["rot_deg"] for r in good])
        t = np.array([r["trans_mm"] for r in good])
        b = np.array([abs(r["depth_bias_mm"]) for r in good])
        sd = np.array([r["depth_sd_mm"] for r in good])
        lines.append(f"| {name} | {len(good)}{'' if len(good) == len(rs) else f' ({len(rs) - len(good)} failed)'} | "
                     f"{R.mean():.2f} / {np.median(R):.2f} / {R.max():.2f} | {t.mean():.2f} / {np.median(t):.2f} / "
                     f"{t.max():.2f} | {np.mean(t <= 1.0):.2f} | {b.mean():.2f} | {sd.mean():.2f} |")
    if per_seed:
        lines += ["", "| setting | seed | arm | R err deg | t err mm | depth bias mm | depth sd mm | insertion "
                  "correction mm | rounds (last change mm) |", "|---" * 9 + "|"]
        for name, rs in rows.items():
            for r in rs:
                if "failed" in r:
                    lines.append(f"| {name} | {r['seed']} | {r['arm']} | failed: {r['failed']} | | | | | |")
                    continue
                jo = f"{r['insertion_mm']:+.1f}"
                nr = r.get("rounds")
                rd = "-" if nr is None else f"{nr}" + ("" if r.get("last_round_mm") is None
                                                       else f" ({r['last_round_mm']:.2f})")
                lines.append(f"| {name} | {r['seed']} | {r['arm']} | {r['rot_deg']:.2f} | {r['trans_mm']:.2f} | "
                             f"{r['depth_bias_mm']:+.2f} | {r['depth_sd_mm']:.2f} | {jo} | {rd} |")
    return lines


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part.strip():
            out.append(int(part))
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--grid", action="store_true", help="compare kinematic-init settings (GRID) on many "
                   "evaluation-only twins; writes results/init_compare/grid.md")
    p.add_argument("--fps", type=float, default=6.0, help="twin frame rate for --grid")
    p.add_argument("--settings", default="", help="--grid: ';'-separated GRID names to run (default all)")
    p.add_argument("--per-seed", action="store_true", help="--grid: also list every arm-seed")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--noise", default="realistic")
    p.add_argument("--work", default="/tmp/initcmp")
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "init_compare" / "pnp_methods.md"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    psm = PSM.classic_lnd()
    t0 = time.perf_counter()
    if args.grid:
        lines, rows = run_grid(args, work, psm)
        cmd = "python benchmarks/init_compare.py " + " ".join(sys.argv[1:] if argv is None else argv)
        la = os.getloadavg()
        text = "\n".join(["# Kinematic-init settings on many twin seeds (issue 7)", "",
                          f"- Command: `{cmd.strip()}`",
                          f"- Date {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; 2-core CPU shared "
                          f"with other jobs (load 1/5/15 min at the end {la[0]:.1f} / {la[1]:.1f} / {la[2]:.1f}); "
                          f"wall {(time.perf_counter() - t0) / 60:.1f} min",
                          f"- Twins: seeds {args.seeds}, 5 evaluation-only videos x {args.frames} frames at "
                          f"{args.fps:g} fps, noise `{args.noise}`; init on every {args.stride}th frame of video 0 "
                          "with the labels; kinematic_init + fit_hand_eye (no rendering); T error vs the oracle "
                          "of videos 1-4; depth = error of the per-frame jaw pivots along the viewing ray "
                          "(bias = mean per arm-seed, sd = spread per arm-seed).", ""] + lines) + "\n"
        out = Path(args.out)
        if out.name == "pnp_methods.md":
            out = out.with_name("grid.md")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
        print(text)
        return
    results = {}
    for s in tqdm(_seeds(args.seeds), desc="seeds"):
        results[s] = run_seed(s, args, work, psm)
    wall = time.perf_counter() - t0
    cmd = "python benchmarks/init_compare.py " + " ".join(sys.argv[1:] if argv is None else argv)
    text = markdown(results, args, cmd.strip(), wall)
    out = Path(args.out)
    for path, body in ((out, text), (out.with_suffix(".json"), json.dumps(results, indent=1, default=str))):
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(body)
        os.replace(tmp, path)
    print(text)


if __name__ == "__main__":
    main()
