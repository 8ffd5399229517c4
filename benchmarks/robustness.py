"""Robustness benchmark (issue 28): calibrate twins of varied worlds, each variation axis alone at several
levels and all axes at once, with surgcalib, the keypoint-only pnp-kabsch and the classical AX=XB methods,
on 60- and 200-frame calibration videos. Writes a markdown page (``--out``) and a JSON beside it.

    nice python benchmarks/robustness.py --seeds 20-22 --role report --work /tmp/robust \\
        --out benchmarks/results/robustness/axes_severe_60f.md

A *case* is one twin, ``(seed, axis, level, frames)``: video 0 is the rendered calibration video of
``frames`` frames, videos 1.. are evaluation-only (labels, kinematics and truth, no images) of
``--eval-frames`` frames, the same for every calibration length. A *cell* is a case and a method. The lag
of video 0 is estimated as a user would (``surgcalib lag --write``: the best guess, confident or not) unless
``--lag truth``; the evaluation pairs its videos with their true lag. The AX=XB methods
(``surgcalib.calib.axxb.classical_hand_eye``) run on the pnp-kabsch run's per-frame PnP poses:
``T_cam_tool = T_cam_shaft · T_shaft_tip`` (reported wrist joints) against the reported ``T_base_tip``.
``--work`` is resumable: a cell whose ``cell.json`` exists is read, not recomputed.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from surgcalib.calib.axxb import METHODS as AXXB_METHODS
from surgcalib.calib.axxb import classical_hand_eye
from surgcalib.calib.config import CalibConfig
from surgcalib.calib.run import run_calibration
from surgcalib.data.calibration_file import Calibration, write_calibration
from surgcalib.data.lag import estimate_lag
from surgcalib.data.lag_file import LAG_FILE_NAME, read_lag_file, write_lag_file
from surgcalib.data.recording import load_recording
from surgcalib.data.synth.world import AXES, VARY_LEVELS
from surgcalib.dataclass_io import flatten, merge
from surgcalib.errors import DataError, SurgcalibError
from surgcalib.eval.evaluate import compare, parse_videos
from surgcalib.io import atomic_path, atomic_write_json
from surgcalib.kinematics import PSM

from _twin import commit, ensure_twin, method_metrics, oracle_metrics, write_page  # beside this script
from machine import machine  # beside this script

ARMS = ("PSM1", "PSM3")
METHODS = ("surgcalib", "pnp-kabsch")
AXXB = ("tsai", "park", "horaud", "andreff", "daniilidis")
POSES = "hand_eye_poses.npz"
#: the stages after the per-frame poses, which --redo-final recomputes from a cell's checkpoints
FINAL_STAGES = ("handeye", "select", "uncertainty")
#: goals of issue 28: mean 3D tip error / oracle floor, T error at the longest calibration (deg, mm)
GOAL_RATIO, GOAL_DEG, GOAL_MM = 1.2, 1.0, 1.0


@dataclass(frozen=True)
class Case:
    """One twin: a seed, a variation axis ("all": every axis at once), a level and a calibration length."""

    seed: int
    axis: str
    level: str
    frames: int

    @property
    def name(self) -> str:
        return f"s{self.seed}_{self.axis}_{self.level}_{self.frames}f"


def twin_kwargs(case: Case, args) -> dict:
    """What ``write_twin`` is given for every video of the case's twin (``args.size``, ``args.fps``)."""
    return dict(size=args.size, seed=case.seed, noise="realistic", fps=args.fps, progress=False,
                vary=case.level, vary_axes="all" if case.axis == "all" else [case.axis])


def write_case_twin(case: Case, args, root: Path) -> float:
    """The case's twin (module docstring); returns the seconds spent writing it."""
    common = twin_kwargs(case, args)
    s = ensure_twin(root, [0], frames=case.frames, images=True, **common)
    return s + ensure_twin(root, list(range(1, args.videos)), frames=args.eval_frames, images=False, **common)


def true_lag(root: Path, video: int) -> int:
    return int(json.loads((root / f"{video:06d}" / "ground_truth.json").read_text())["lag"])


def set_lag(root: Path, mode: str, video: int = 0) -> dict:
    """Write ``video``'s lag file unless it is there: the truth with ``mode="truth"``, else the estimate as
    ``surgcalib lag --write`` writes it (the best guess, confident or not; the notes say which)."""
    path = root / f"{video:06d}" / LAG_FILE_NAME
    truth = true_lag(root, video)
    if not path.is_file():
        if mode == "truth":
            write_lag_file(path, {a: truth for a in ARMS})
        else:
            rec = load_recording(root, video, size=None, lag=0)
            lags, notes = {}, {}
            for a in rec.arms:
                try:
                    e = estimate_lag(rec, a)
                except DataError as exc:  # too few labelled frames: calibrate without a lag, as a user would
                    lags[a], notes[a] = 0, {"error": str(exc)}
                    continue
                lags[a] = e.lag
                notes[a] = {"lag": e.lag, "confident": e.confident, "reason": e.reason}
            rec.close()
            write_lag_file(path, lags, notes)
    return {"true": truth, "applied": read_lag_file(path)}


def hand_eye_poses(result, root: Path) -> dict[str, dict[str, np.ndarray]]:
    """Per arm, the AX=XB inputs of the frames with a PnP pose: ``T_cam_tool`` (the PnP shaft pose carried
    to the tool tip by the reported wrist joints), ``T_base_tip`` (reported measured_cp), the frames."""
    psm = PSM.classic_lnd()
    rec = load_recording(root, 0, size=None, arms=list(result.arms))  # the lag file, as the calibration
    out = {}
    for arm, r in result.arms.items():
        ok = np.asarray(r.init.ok, bool) & np.isfinite(r.init.T_cam_shaft).all(axis=(1, 2))
        f = psm.instrument_frames(*(torch.as_tensor(np.asarray(a)[ok], dtype=torch.float64)
                                    for a in (r.init.T_cam_shaft, r.init.alpha, r.init.theta_l, r.init.theta_r)))
        out[arm] = {"T_cam_tool": f.tip.numpy(), "T_base_tip": np.asarray(rec.cp[arm])[r.frames[ok]],
                    "frames": np.asarray(r.frames)[ok], "tried": np.array(len(r.frames))}
    rec.close()
    return out


def save_poses(path: Path, poses: dict[str, dict[str, np.ndarray]]) -> None:
    with atomic_path(path, keep_suffix=True) as tmp:
        np.savez(tmp, **{f"{arm}/{k}": v for arm, p in poses.items() for k, v in p.items()})


def load_poses(path: Path) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    with np.load(path) as z:
        for key in z.files:
            arm, k = key.split("/")
            out.setdefault(arm, {})[k] = z[key]
    return out


def own_floor(root: Path, d: Path) -> dict:
    """The rigid fit of the twin's *true* jaw pivots of the calibration frames onto the reported ones (the
    applied lag): what a calibration that recovered every calibration-frame pose exactly would give."""
    from surgcalib.eval.ground_truth import load_truth
    from surgcalib.geometry.registration import kabsch_umeyama

    t0 = time.perf_counter()
    rec = load_recording(root, 0, size=None)
    truth, Ts = load_truth(rec), {}
    for arm in rec.arms:
        p = np.asarray(rec.cp[arm])[:, :3, 3]
        ok = np.asarray(rec.valid[arm], bool) & np.isfinite(p).all(axis=1)
        Ts[arm] = np.asarray(kabsch_umeyama(torch.as_tensor(p[ok]), torch.as_tensor(truth.ee[arm][ok])).T,
                             dtype=np.float64)
    rec.close()
    d.mkdir(parents=True, exist_ok=True)
    cal = write_calibration(d / "calibration.json", Calibration.from_transforms(Ts, method="own-floor"))
    return {"failed": {}, "arms": {a: {"tried": 0, "used": 0, "kept": 0} for a in Ts}, "calibration": str(cal),
            "wall_s": time.perf_counter() - t0}


def case_config(case: Case, method: str, args) -> CalibConfig:
    """The settings of the case's calibration with ``method`` (``--config`` over the defaults)."""
    return CalibConfig(seed=case.seed).updated(merge(args.config, {"method": method}), "--config")


def calibrate(case: Case, method: str, root: Path, d: Path, args) -> dict:
    """One surgcalib / pnp-kabsch calibration of the case (its ``calibration.json`` in ``d``)."""
    cfg = case_config(case, method, args)
    t0 = time.perf_counter()
    try:
        res = run_calibration(root, 0, d, config=cfg, frames=f"0:{case.frames}:1", size=args.work_size,
                              resume=True, plots=False)
    except DataError as exc:
        return {"wall_s": time.perf_counter() - t0, "failed": {a: str(exc) for a in ARMS}, "arms": {}}
    arms = {a: {"tried": int(len(r.frames)), "used": int(r.used.sum()), "kept": int(r.fit.inliers.sum()),
                "returned": r.selection.get("returned"), "reason": r.selection.get("reason")}
            for a, r in res.result.arms.items()}
    if method == "pnp-kabsch":
        save_poses(d / POSES, hand_eye_poses(res.result, root))
    return {"wall_s": time.perf_counter() - t0, "failed": dict(res.result.failed), "arms": arms,
            "calibration": str(res.calibration)}


def axxb(method: str, poses_path: Path, d: Path) -> dict:
    """A classical AX=XB calibration (``method``) on the pnp-kabsch run's poses, written to ``d``."""
    if not poses_path.is_file():
        why = f"no PnP poses: the pnp-kabsch calibration failed ({poses_path} missing)"
        return {"failed": {a: why for a in ARMS}, "arms": {}, "wall_s": 0.0}
    t0 = time.perf_counter()
    poses, Ts, failed = load_poses(poses_path), {}, {}
    for arm, p in poses.items():
        try:  # too few or too similar poses, no convergence, or a result that is not rigid: the arm fails
            T = classical_hand_eye(p["T_base_tip"], p["T_cam_tool"], method).T_cam_base
            Ts[arm] = Calibration.from_transforms({arm: T}).arms[arm].T_cam_base
        except (DataError, cv2.error) as exc:
            failed[arm] = " ".join(str(exc).split())
    out = {"failed": failed, "arms": {a: {"tried": int(p["tried"]), "used": int(len(p["frames"])),
                                          "kept": int(len(p["frames"]))} for a, p in poses.items() if a in Ts}}
    if Ts:
        out["calibration"] = str(write_calibration(d / "calibration.json",
                                                   Calibration.from_transforms(Ts, method=f"axxb-{method}")))
    out["wall_s"] = time.perf_counter() - t0
    return out


def score(root: Path, runs: dict[str, dict], args, extra=None) -> None:
    """Add each run's per-arm figures (3D tip error, floor, ratio, T error) from the evaluation videos;
    ``extra(ev, arm)``, when given, returns more figures of an arm's evaluation to add."""
    videos = list(range(1, args.videos))
    lags = {v: true_lag(root, v) for v in videos}
    for arm in ARMS:
        cals = {m: r["calibration"] for m, r in runs.items() if arm in r["arms"] and "calibration" in r}
        if not cals:
            continue
        evs = compare(root, cals, videos=videos, out=None, size=args.work_size, arms=[arm], lag=lags, plots=False,
                      progress=False)
        for m, ev in evs.items():
            got, floor = method_metrics(ev.metrics)[arm], oracle_metrics(ev.metrics)[arm]["tip_3d_mm_mean"]
            runs[m]["arms"][arm].update(rot_deg=got["rot_deg"], trans_mm=got["trans_mm"], floor_mm=floor,
                                        **({} if extra is None else extra(ev, arm)))
            if got["tip_3d_mm_mean"] is None:  # no evaluation frame has a tip this transform puts in view
                runs[m]["failed"][arm] = "evaluation: no tip error measurable (the tips fall outside the view)"
            else:
                runs[m]["arms"][arm].update(tip_3d_mm=got["tip_3d_mm_mean"], ratio=got["tip_3d_mm_mean"] / floor)


def reopen_final_stages(d: Path, config: dict) -> bool:
    """Take :data:`FINAL_STAGES` out of the finished stages of the checkpoints in ``d``, so that a resumed
    calibration recomputes them with today's code from the same per-frame poses (False: no checkpoint).
    Settings of those stages alone (``handeye.select*``, ``uncertainty.*``) may differ from the checkpoint's
    and take ``config``'s values; any other difference is refused."""
    cks = sorted((d / "checkpoint").glob("*.pt"))
    for ck in cks:
        stored = torch.load(ck, map_location="cpu", weights_only=False)
        old, new = flatten(stored["config"]), flatten(config)
        other = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k)
                       and not k.startswith(("handeye.select", "uncertainty.")))
        if other:
            raise SurgcalibError(f"{ck}: made with other settings of the stages before the hand-eye fit ({other})")
        stored["config"] = config
        st = stored["state"]
        st.done = [s for s in st.done if s not in FINAL_STAGES]
        st.fit, st.candidate, st.selection, st.uncertainty = None, None, {}, None  # nothing stale if one is off
        with atomic_path(ck) as tmp:
            torch.save(stored, tmp)
    return bool(cks)


def redoing(args, cell: dict, d: Path, config: dict) -> bool:
    """Whether ``--redo-final`` recomputes the final stages of the finished ``cell`` (calibrated in ``d`` with
    ``config``): asked for, not yet redone at this commit, and with checkpoints, which are reopened."""
    return bool(args.redo_final) and cell.get("final_redone") != commit() and reopen_final_stages(d, config)


def redone(new: dict, old: dict) -> dict:
    """``new``, a redone cell's figures, with ``old``'s times (the per-frame poses, and so the time, are the
    original run's) and the commit it was redone at."""
    return {**new, **{k: old[k] for k in ("wall_s", "cpu_s") if k in old}, "final_redone": commit()}


def run_case(case: Case, args, pbar) -> dict[str, dict]:
    """Every cell of ``case`` (read where done, else computed and written atomically); with
    ``--redo-final``, a surgcalib cell not yet redone at this commit has its final stages recomputed."""
    root, cells = args.work / "twins" / case.name, args.work / "cells" / case.name
    names = list(args.methods) + [f"axxb-{m}" for m in args.axxb] + ["own-floor"]
    done = {m: json.loads((cells / m / "cell.json").read_text()) for m in names
            if (cells / m / "cell.json").is_file()}
    redo = {m: done.pop(m) for m in list(done)
            if m == "surgcalib" and redoing(args, done[m], cells / m, case_config(case, m, args).to_dict())}
    todo = [m for m in names if m not in done]
    pbar.update(len(done))
    if not todo:
        return done
    pbar.set_postfix_str(case.name)
    synth_s = write_case_twin(case, args, root)
    lag = set_lag(root, args.lag)
    runs = {}
    for m in todo:
        if m == "own-floor":
            runs[m] = own_floor(root, cells / m)
        elif m.startswith("axxb-"):
            runs[m] = axxb(m[5:], cells / "pnp-kabsch" / POSES, cells / m)
        else:
            runs[m] = calibrate(case, m, root, cells / m, args)
        if m in redo:
            runs[m] = redone(runs[m], redo[m])
    score(root, runs, args)
    for m, r in runs.items():
        cell = {**vars(case), "method": m, "synth_s": synth_s, "lag": lag, **r}
        (cells / m).mkdir(parents=True, exist_ok=True)
        atomic_write_json(cells / m / "cell.json", cell, indent=1)
        done[m] = cell
        pbar.update(1)
    return done


def check_work(work: Path, settings: dict) -> None:
    """Refuse a work folder made with other twin or calibration settings (its cells would not match)."""
    path = work / "settings.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if old != settings:
            raise SurgcalibError(f"{path}: this work folder was made with {old}, not {settings}; use another --work")
    else:
        work.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, settings, indent=1)


# ------------------------------------------------------------------------------------------------- the page
def samples(cells: list[dict], method: str, key: str) -> list[float]:
    """``key`` of every arm of ``method``'s cells; a failed arm counts as +inf."""
    out = []
    for c in (c for c in cells if c["method"] == method):
        out += [float(c["arms"][a][key]) if a in c["arms"] and key in c["arms"][a] else float("inf") for a in ARMS]
    return out


def mean_worst(v: list[float]) -> str:
    """``mean (worst)`` of the finite values, and how many failed."""
    a = np.asarray(v, dtype=float)
    ok, bad = a[np.isfinite(a)], int((~np.isfinite(a)).sum())
    return ("–" if not ok.size else f"{ok.mean():.2f} ({ok.max():.2f})") + (f", {bad} failed" if bad else "")


def accuracy_table(cells: list[dict], names: list[str], rows: list[tuple[str, str]]) -> list[str]:
    head = "| axis | level | " + " | ".join(f"{m} ratio | {m} T deg / mm" for m in names) + " |"
    lines = [head, "|---" * (2 + 2 * len(names)) + "|"]
    for axis, level in rows:
        sel = [c for c in cells if (c["axis"], c["level"]) == (axis, level)]
        vals = []
        for m in names:
            vals += [mean_worst(samples(sel, m, "ratio")),
                     f"{mean_worst(samples(sel, m, 'rot_deg'))} / {mean_worst(samples(sel, m, 'trans_mm'))}"]
        lines.append(f"| {axis} | {level} | " + " | ".join(vals) + " |")
    return lines


def detail_table(cells: list[dict], names: list[str], rows: list[tuple[str, str]]) -> list[str]:
    """Frames kept (hand-eye inliers / tried), the estimate surgcalib returned, wall time per cell."""
    lines = ["| axis | level | " + " | ".join(f"{m} kept / tried" for m in names)
             + " | surgcalib returned | lag true → applied | wall s (" + ", ".join(names) + ") |",
             "|---" * (5 + len(names)) + "|"]
    for axis, level in rows:
        sel = [c for c in cells if (c["axis"], c["level"]) == (axis, level)]
        kept = []
        for m in names:
            arms = [a for c in sel if c["method"] == m for a in c["arms"].values()]
            kept.append(f"{np.mean([a['kept'] for a in arms]):.0f} / {np.mean([a['tried'] for a in arms]):.0f}"
                        if arms else "–")
        ret: dict[str, int] = {}
        for c in (c for c in sel if c["method"] == "surgcalib"):
            for a in c["arms"].values():
                ret[str(a.get("returned"))] = ret.get(str(a.get("returned")), 0) + 1
        lags = sorted({f"{c['lag']['true']}→{'/'.join(str(v) for v in c['lag']['applied'].values())}" for c in sel})
        wall = ", ".join(f"{np.mean([c['wall_s'] for c in sel if c['method'] == m] or [np.nan]):.0f}" for m in names)
        lines.append(f"| {axis} | {level} | " + " | ".join(kept) + " | "
                     + (", ".join(f"{k} {v}" for k, v in sorted(ret.items())) or "–")
                     + f" | {', '.join(lags)} | {wall} |")
    return lines


def goals(cells: list[dict], names: list[str], longest: int) -> list[str]:
    """Per method: share of arm-cells within the floor ratio, not above pnp-kabsch, within the T goal."""
    base = {(c["seed"], c["axis"], c["level"], c["frames"], a): v.get("tip_3d_mm", np.inf)
            for c in cells if c["method"] == "pnp-kabsch" for a, v in c["arms"].items()}
    lines = []
    for m in names:
        mine = [(c, a) for c in cells if c["method"] == m for a in ARMS]
        err = [(c["arms"].get(a, {}), (c["seed"], c["axis"], c["level"], c["frames"], a)) for c, a in mine]
        ratio = [v.get("ratio", np.inf) <= GOAL_RATIO for v, _ in err]
        below = [v.get("tip_3d_mm", np.inf) <= base.get(k, np.inf) for v, k in err if k in base]
        tgoal = [v.get("rot_deg", np.inf) <= GOAL_DEG and v.get("trans_mm", np.inf) <= GOAL_MM
                 for (v, k) in err if k[3] == longest]
        part = [f"ratio <= {GOAL_RATIO}: {sum(ratio)}/{len(ratio)}"]
        if m != "pnp-kabsch":
            part.append(f"not above pnp-kabsch: {sum(below)}/{len(below)}")
        part.append(f"T within {GOAL_DEG:g} deg / {GOAL_MM:g} mm at {longest} frames: {sum(tgoal)}/{len(tgoal)}")
        lines.append(f"- **{m}**: " + "; ".join(part))
    return lines


def failures(cells: list[dict]) -> list[str]:
    """One line per failed arm of a cell, with the reason."""
    return [f"- {c['seed']} / {c['axis']} / {c['level']} / {c['frames']} frames, {c['method']}, {arm}: {why[:200]}"
            for c in cells for arm, why in sorted(c["failed"].items())]


def page_head(title: str, script: str, args, wall: float) -> list[str]:
    """A results page's title and its command, machine, date, commit and role lines (``args``: the run's
    parsed arguments, with ``argv``, ``seeds_text``, ``role`` and ``chosen_on``)."""
    role = (f"**choose**: seeds {args.seeds_text} were used to choose settings; nothing on this page is a "
            "held-out figure" if args.role == "choose" else
            f"**report**: seeds {args.seeds_text} were never used to choose settings"
            + (f" (settings chosen on seeds {args.chosen_on})" if args.chosen_on else ""))
    return [f"# {title}", "",
            f"- Command: `python benchmarks/{script} {shlex.join(args.argv)}`",
            f"- Machine: {machine()}; {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC; commit {commit()}; "
            f"wall time of this run {wall / 60:.1f} min (cells already in --work are read, not recomputed)",
            f"- Role: {role}"]


def redone_line(cells: list[dict]) -> list[str]:
    """The page line that says which cells had their final stages recomputed (``--redo-final``), if any."""
    at = sorted({c["final_redone"] for c in cells if c.get("final_redone")})
    n = sum(bool(c.get("final_redone")) for c in cells)
    return [f"- `--redo-final`: {n} surgcalib cells had their hand-eye, selection and uncertainty stages recomputed "
            f"at commit {', '.join(at)} from their checkpointed per-frame poses; everything before those stages, "
            "and the wall times, are the original run's"] if at else []


def page(cells: list[dict], args, wall: float) -> list[str]:
    names = list(args.methods) + [f"axxb-{m}" for m in args.axxb] + ["own-floor"]
    rows = [(a, lv) for a in args.axes for lv in args.levels]
    text = page_head("Robustness benchmark (issue 28)", "robustness.py", args, wall) + [
            f"- Twin: {args.size[0]}x{args.size[1]} at {args.fps:g} fps (calibrated and evaluated at "
            f"{args.work_size[0]}x{args.work_size[1]}), realistic kinematic error plus the world's "
            f"variation; calibration on video 0 ({', '.join(map(str, args.frames))} frames, labels + true masks), "
            f"evaluation on videos 1-{args.videos - 1} ({args.eval_frames} frames each, with their true lag); "
            f"lag of video 0: {args.lag}; config overrides {args.config or 'none'}",
            *redone_line(cells),
            "- Per cell: ratio = mean 3D tip error / the rigid oracle's (the floor); T error vs the oracle transform "
            "(deg, mm at the workspace centroid). Each entry: mean over seeds and arms (worst arm-seed in "
            "brackets); a failed arm counts as failed, not in the mean. AX=XB: OpenCV's calibrateHandEye on "
            "the pnp-kabsch run's PnP poses.", "", "## Goals", ""]
    longest = max(args.frames)
    text += goals(cells, names, longest)
    for f in args.frames:
        sel = [c for c in cells if c["frames"] == f]
        text += ["", f"## {f}-frame calibration", ""] + accuracy_table(sel, names, rows)
        text += ["", "Frames kept (hand-eye inliers / tried, mean over seeds and arms), the estimate surgcalib "
                 "returned (arm-seeds), lag (true → applied per arm), mean wall time of a calibration:", ""]
        text += detail_table(sel, names, rows)
    failed = failures(cells)
    return text + (["", "## Failed arms (seed / axis / level / frames, method, arm)", ""] + failed if failed else [])


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", required=True, help="e.g. 20-22 or 1,4,7")
    ap.add_argument("--axes", default=",".join(AXES + ("all",)), help="variation axes; 'all' = every axis at once")
    ap.add_argument("--levels", default="low,realistic,severe")
    ap.add_argument("--frames", default="60,200", help="calibration video lengths")
    ap.add_argument("--eval-frames", type=int, default=200, help="frames of each evaluation video")
    ap.add_argument("--videos", type=int, default=3, help="videos per twin: the calibration video and V-1 evaluation")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--size", default="640x512", help="WxH of the twin's images")
    ap.add_argument("--work-size", default=None,
                    help="WxH the calibrations and evaluations work at (default: --size; `calibrate`'s is 640x512)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--axxb", default=",".join(AXXB),
                    help=f"classical hand-eye methods of {', '.join(AXXB_METHODS)} ('' for none)")
    ap.add_argument("--config", default="{}", help="JSON nested CalibConfig overrides (every calibration)")
    ap.add_argument("--lag", default="estimate", choices=("estimate", "truth"), help="video 0's lag")
    ap.add_argument("--role", default="choose", choices=("choose", "report"))
    ap.add_argument("--chosen-on", default="", help="with --role report: the seeds settings were chosen on")
    ap.add_argument("--work", type=Path, required=True, help="resumable scratch folder")
    ap.add_argument("--redo-final", action="store_true",
                    help="recompute the hand-eye, selection and uncertainty stages of the surgcalib cells in "
                         "--work from their checkpointed per-frame poses, with today's code")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "robustness" / "page.md")
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    split = lambda s: [v.strip() for v in s.split(",") if v.strip()]  # noqa: E731
    args.seeds_text, args.seeds = args.seeds, parse_videos(args.seeds)
    args.axes, args.levels, args.methods, args.axxb = (split(args.axes), split(args.levels), split(args.methods),
                                                       split(args.axxb))
    args.frames = [int(v) for v in split(args.frames)]
    args.size = tuple(int(v) for v in args.size.lower().split("x"))
    args.work_size = args.size if args.work_size is None else tuple(int(v) for v in args.work_size.lower().split("x"))
    args.config = json.loads(args.config)
    bad = ([a for a in args.axes if a not in AXES + ("all",)] + [lv for lv in args.levels if lv not in VARY_LEVELS]
           + [m for m in args.methods if m not in METHODS] + [m for m in args.axxb if m not in AXXB_METHODS])
    if bad or len(args.size) != 2 or len(args.work_size) != 2 or args.videos < 2:
        ap.error(f"unknown names {bad}, or --size / --work-size not WxH, or --videos < 2")
    if args.axxb and "pnp-kabsch" not in args.methods:
        ap.error("--axxb runs on the pnp-kabsch run's PnP poses: add pnp-kabsch to --methods")
    return args


def run_cells(args, cases: list[Case], run_case, per_case: int) -> tuple[list[dict], float]:
    """Every cell of ``cases`` in ``args.work`` (checked against the run's twin and calibration settings;
    ``run_case(case, args, pbar)`` returns a case's cells by name) and the wall seconds it took."""
    settings = {"size": list(args.size), "fps": args.fps, "videos": args.videos, "eval_frames": args.eval_frames,
                "config": args.config, "lag": args.lag}
    if args.work_size != args.size:
        settings["work_size"] = list(args.work_size)
    check_work(args.work, settings)
    cells, t0 = [], time.perf_counter()
    with tqdm(total=len(cases) * per_case, desc="cells", unit="cell") as pbar:
        for case in cases:
            cells += list(run_case(case, args, pbar).values())
    return cells, time.perf_counter() - t0


def main(argv=None) -> int:
    args = parse_args(argv)
    cases = [Case(s, a, lv, f) for f in args.frames for s in args.seeds for a in args.axes for lv in args.levels]
    cells, wall = run_cells(args, cases, run_case, len(args.methods) + len(args.axxb))
    text = page(cells, args, wall)
    write_page(args.out, text, cells)
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
