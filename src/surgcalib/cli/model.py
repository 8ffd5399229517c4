"""``surgcalib model build`` and ``surgcalib model fit``: make an instrument model, learn its appearance."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal, Optional

import typer

from surgcalib.arms import ARM_NUMBERS
from surgcalib.cli import app
from surgcalib.cli._errors import reported_errors
from surgcalib.cli._options import (
    DataArg,
    VideoOpt,
    out_option,
    parse_frames,
    parse_size,
    size_option,
)
from surgcalib.errors import DataError

if TYPE_CHECKING:
    import torch

model_app = typer.Typer(help="Articulated Gaussian instrument models: build, fit appearance.", no_args_is_help=True)
app.add_typer(model_app, name="model")


#: Where ``model fit`` takes the instrument poses from.
PoseSource = Literal["truth", "kinematics"]


@model_app.command("build")
def build(
    out: Annotated[Path, out_option("Output model file (.ply, 3DGS layout + part labels).")],
    from_meshes: Annotated[Optional[Path], typer.Option(
        help="Folder of instrument meshes (e.g. the dVRK ROS model's meshes/psm); placed by its layout.json "
             "or the dVRK URDF layout. Without it the procedural LND is built.")] = None,
    layout: Annotated[Optional[Path], typer.Option(help="Mesh layout JSON (placement of each mesh per part).")] = None,
    n: Annotated[int, typer.Option("--n", help="Number of Gaussians.")] = 20000,
    seed: Annotated[int, typer.Option(help="Sampling seed.")] = 0,
    shaft_length: Annotated[float, typer.Option(help="Modelled shaft length proximal of the pitch axis (mm).")] = 100.0,
    jaw_length: Annotated[float, typer.Option(help="Stretch mesh jaws to this length (mm); 0 keeps them.")] = 10.2,
) -> None:
    """Build an instrument model from the LND's geometry (default) or from meshes, and save it."""
    from surgcalib.instrument import LNDGeometry, procedural, save_ply
    from surgcalib.instrument import from_meshes as build_from_meshes

    geometry = LNDGeometry(shaft_length=shaft_length / 1000.0)
    with reported_errors():
        if from_meshes is None:
            model = procedural(n, seed=seed, geometry=geometry)
        else:
            model = build_from_meshes(from_meshes, layout=layout, n_gaussians=n, seed=seed, geometry=geometry,
                                      jaw_length=jaw_length / 1000.0 if jaw_length > 0 else None)
        save_ply(model, out)
    counts = ", ".join(f"{k} {v}" for k, v in model.counts().items())
    typer.echo(f"wrote {out}: {model.n} Gaussians ({counts}), builder {model.metadata.get('builder')}")


def _true_parts(folder: Path, arm: str, frames: list[int]) -> torch.Tensor:
    """Part poses from a twin recording's ground_truth.json (true joints, true RCM in the camera)."""
    import torch

    from surgcalib.instrument import pose_from_joints
    from surgcalib.kinematics import PSM

    path = folder / "ground_truth.json"
    if not path.is_file():
        raise DataError(f"{path}: not found; --poses truth needs a twin recording (use --poses kinematics "
                        "with --calibration on real data)")
    gt = json.loads(path.read_text())
    try:
        entry = gt["arms"][arm]
        T_cam_rcm = torch.tensor(entry["T_cam_rcm"], dtype=torch.float64)
        q = torch.tensor(entry["frames"]["joints"], dtype=torch.float64)[frames]
        jaw = torch.tensor(entry["frames"]["jaw"], dtype=torch.float64)[frames]
    except (KeyError, IndexError, TypeError) as e:
        raise DataError(f"{path}: expected arms.{arm}.T_cam_rcm and frames.joints/jaw for frames "
                        f"{frames[0]}..{frames[-1]}: {e}") from None
    return pose_from_joints(PSM.classic_lnd(), q, jaw, T_cam_rcm).T_cam_parts


def _reported_parts(rec, arm: str, frames: list[int], calibration: Path) -> torch.Tensor:
    """Part poses from the reported kinematics mapped by a calibration: T_cam_rcm = T_cam_base cp FK^-1."""
    import torch

    from surgcalib.data import read_calibration
    from surgcalib.geometry import invert
    from surgcalib.instrument import pose_from_joints
    from surgcalib.kinematics import PSM

    cal = read_calibration(calibration)
    if arm not in cal.arms:
        raise DataError(f"{calibration}: no calibration for {arm} (has {sorted(cal.arms)})")
    psm = PSM.classic_lnd()
    q = torch.tensor(rec.joints[arm][frames], dtype=torch.float64)
    jaw_arr = rec.jaw[arm]
    jaw = None if jaw_arr is None else torch.tensor(jaw_arr[frames], dtype=torch.float64)
    cp = torch.tensor(rec.cp[arm][frames], dtype=torch.float64)
    T_cam_base = torch.tensor(cal.arms[arm].T_cam_base, dtype=torch.float64)
    T_cam_rcm = T_cam_base @ cp @ invert(psm.forward(q, jaw).T_rcm_tip)
    return pose_from_joints(psm, q, jaw, T_cam_rcm).T_cam_parts


@model_app.command("fit")
def fit(
    data: DataArg,
    video: VideoOpt,
    out: Annotated[Path, out_option("Output fitted model (.ply; the report goes beside it as .fit.json).")],
    arm: Annotated[str, typer.Option(help="Arm whose instrument to fit (PSM1, PSM2 or PSM3).")] = "PSM1",
    model: Annotated[Optional[Path], typer.Option(help="Starting model (.ply); default: the procedural LND.")] = None,
    poses: Annotated[PoseSource, typer.Option(
        help="truth: the twin's ground_truth.json; kinematics: reported joints mapped by --calibration.")
    ] = "truth",
    calibration: Annotated[Optional[Path], typer.Option(help="calibration.json (for --poses kinematics).")] = None,
    frames: Annotated[str, typer.Option(help="Frames as a slice start:stop:step.")] = "0:200:4",
    holdout: Annotated[int, typer.Option(help="Every HOLDOUT-th selected frame is held out for the report.")] = 5,
    size: Annotated[str, size_option("Working size WxH (frames and masks are resized).")] = "320x256",
    iters: Annotated[int, typer.Option(help="Adam steps.")] = 200,
    batch: Annotated[int, typer.Option(help="Frames per step.")] = 4,
    sh_degree: Annotated[int, typer.Option(help="SH degree of the fitted colour (0..3).")] = 1,
    fit_opacity: Annotated[bool, typer.Option(help="Also fit opacities (with a silhouette term).")] = False,
) -> None:
    """Learn the model's colours (SH) from a recording's frames and masks, geometry fixed.

    Frames are undistorted to the renderer's pinhole. Reports the masked L1 colour error of the
    starting and the fitted model on held-out frames, and writes it beside the model (.fit.json).
    """
    from surgcalib.data import load_recording
    from surgcalib.instrument import load_ply, procedural, save_ply
    from surgcalib.instrument.fit import FitConfig
    from surgcalib.io import atomic_write_json

    if arm not in ARM_NUMBERS:
        raise typer.BadParameter(f"--arm must be one of {sorted(ARM_NUMBERS)}, got {arm!r}")
    if poses == "kinematics" and calibration is None:
        raise typer.BadParameter("--poses kinematics needs --calibration CAL.json")
    with reported_errors():
        rec = load_recording(data, video, size=parse_size(size), undistort=True, arms=[arm])
        kept, images, masks = _fit_frames(rec, arm, parse_frames(frames, rec.n_frames), poses)
        T = _true_parts(rec.folder, arm, kept) if poses == "truth" else \
            _reported_parts(rec, arm, kept, calibration)  # type: ignore[arg-type]
        start = load_ply(model) if model is not None else procedural()
        cfg = FitConfig(iters=iters, batch_size=batch, sh_degree=sh_degree, fit_opacity=fit_opacity)
        res, test, before, after = _fit_and_measure(rec, start, images, T, masks, holdout, cfg)
        save_ply(res.model, out)
        report = {"data": str(data), "video": video, "arm": arm, "poses": poses,
                  "calibration": None if calibration is None else str(calibration), "size": list(rec.size),
                  "frames_train": [n for n, t in zip(kept, test) if not t],
                  "frames_heldout": [n for n, t in zip(kept, test) if t],
                  "iters": iters, "sh_degree": sh_degree, "heldout_l1_before": float(before.mean()),
                  "heldout_l1_after": float(after.mean()), "train_l1_before": float(res.initial_error.mean()),
                  "train_l1_after": float(res.final_error.mean()), "loss_history": res.history}
        report_path = out.with_suffix(".fit.json")
        atomic_write_json(report_path, report, end="", indent=1)
    typer.echo(f"wrote {out} and {report_path}")
    typer.echo(f"held-out masked L1 colour error ({int(test.sum())} frames, 0..255 scale): "
               f"{255 * report['heldout_l1_before']:.1f} before -> {255 * report['heldout_l1_after']:.1f} after")


def _fit_and_measure(rec, start, images: torch.Tensor, T: torch.Tensor, masks: torch.Tensor, holdout: int, cfg):
    """Fit ``start``'s appearance on all but every ``holdout``-th frame and measure both models on those:
    ``(FitResult, held-out flags [N], held-out error before [M], after [M])``."""
    import torch

    from surgcalib.instrument.fit import fit_appearance, photometric_error
    from surgcalib.render import PinholeCamera

    test = torch.zeros(len(images), dtype=torch.bool)
    test[::holdout] = True
    W, H = rec.size
    cam = PinholeCamera(torch.tensor(rec.camera.K_left, dtype=torch.float32), W, H)
    T = T.to(torch.float32)
    res = fit_appearance(start, images[~test], T[~test], masks[~test], cam, cfg)
    before = photometric_error(start, images[test], T[test], masks[test], cam)
    after = photometric_error(res.model, images[test], T[test], masks[test], cam)
    return res, test, before, after


def _fit_frames(rec, arm: str, idx: list[int], poses: PoseSource):
    """The selected frames with a usable mask of ``arm`` (and valid kinematics for ``--poses kinematics``):
    ``(kept frame numbers, images [N, H, W, 3], masks [N, H, W] bool)`` as torch tensors."""
    import numpy as np
    import torch

    masks_np, imgs_np, kept = [], [], []
    for n in idx:
        m = rec.mask(n)
        if m is None or (poses == "kinematics" and not rec.valid[arm][n]):
            continue
        sel = m == ARM_NUMBERS[arm]
        if sel.sum() < 20:
            continue
        kept.append(n)
        masks_np.append(sel)
        imgs_np.append(rec.frame(n))
    if len(kept) < 2:
        raise DataError(f"{rec.folder}: fewer than 2 of the {len(idx)} selected frames have a usable "
                        f"mask of {arm} (masks_left/, value {ARM_NUMBERS[arm]})")
    return kept, torch.from_numpy(np.stack(imgs_np)), torch.from_numpy(np.stack(masks_np))
