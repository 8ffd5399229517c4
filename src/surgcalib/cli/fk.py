"""``surgcalib fk``: forward kinematics of a PSM + LND for one joint vector (a quick check tool)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from surgcalib.arms import ARMS, IDS_TEXT
from surgcalib.cli import app
from surgcalib.cli._errors import reported_errors
from surgcalib.errors import SurgcalibError


#: Built-in arm + tool pairs.
ArmKind = Literal["classic", "si"]


def _parse_q(text: str) -> list[float]:
    try:
        q = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise typer.BadParameter(f"expected 6 comma-separated numbers, got {text!r}") from None
    if len(q) != 6:
        raise typer.BadParameter(f"expected 6 comma-separated numbers (q1..q6), got {len(q)}: {text!r}")
    return q


@app.command("fk")
def fk(
    q: Annotated[
        str,
        typer.Option(
            "--q",
            help="Joints q1..q6, comma-separated: yaw, pitch (rad), insertion (m), roll, wrist pitch, wrist yaw "
            "(rad), as in dVRK measured_jp.",
        ),
    ],
    jaw: Annotated[float, typer.Option(help="Total jaw opening (rad); clamped at 0 for the geometry.")] = 0.0,
    arm: Annotated[
        ArmKind, typer.Option(help="Built-in pair: classic = Classic PSM + LND 400006, si = Si PSM + LND 420006.")
    ] = "classic",
    arm_json: Annotated[
        Optional[Path], typer.Option(help="Your own dVRK arm file (e.g. PSM.json); needs --tool-json.")
    ] = None,
    tool_json: Annotated[
        Optional[Path], typer.Option(help="Your own dVRK tool file (e.g. LARGE_NEEDLE_DRIVER_400006.json).")
    ] = None,
    surgpose_arm: Annotated[str, typer.Option(
        help=f"Label keypoints with the ids of this arm, one of {', '.join(ARMS)} ({IDS_TEXT}).")] = "PSM1",
    check_limits: Annotated[bool, typer.Option(help="Fail when a joint is outside its limits.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object (metres) instead of text.")] = False,
) -> None:
    """Print local/measured_cp (the tool-tip pose relative to the RCM), the jaw tips and the SurgPose
    keypoints for one joint vector. Positions are printed in mm (JSON output: metres)."""
    import torch

    from surgcalib.geometry.se3 import matrix_to_quat
    from surgcalib.kinematics import PSM, keypoint_ids

    values = _parse_q(q)
    if (arm_json is None) != (tool_json is None):
        raise typer.BadParameter("--arm-json and --tool-json go together")
    with reported_errors():
        psm = PSM.from_dvrk_json(arm_json, tool_json) if arm_json else (
            PSM.classic_lnd() if arm == "classic" else PSM.si_lnd()
        )
    try:
        ids = keypoint_ids(surgpose_arm)
    except SurgcalibError as exc:
        raise typer.BadParameter(str(exc), param_hint="'--surgpose-arm'") from None
    try:
        pose = psm.forward(torch.tensor(values, dtype=torch.float64), torch.tensor(jaw, dtype=torch.float64),
                           check_limits=check_limits)
    except SurgcalibError as exc:  # a joint of --q outside the arm's limits
        raise typer.BadParameter(str(exc), param_hint="'--q'") from None
    T = pose.T_rcm_tip
    quat = matrix_to_quat(T[:3, :3])
    if as_json:
        typer.echo(json.dumps({
            "psm": psm.name, "q": values, "jaw": jaw, "jaw_used": float(pose.jaw),
            "measured_cp_local": T.tolist(), "quaternion_xyzw": quat.tolist(),
            "jaw_tips": {"left": pose.tips[0].tolist(), "right": pose.tips[1].tolist()},
            "keypoints": {str(i): p.tolist() for i, p in zip(ids, pose.keypoints)},
        }, indent=2))
        return
    _print_text(psm.name, values, jaw, pose, quat, ids, surgpose_arm)


def _print_text(name: str, values: list[float], jaw: float, pose, quat, ids: list[int], surgpose_arm: str) -> None:
    """The text output of ``fk``: the pose in mm, the jaw tips and the keypoints."""
    from surgcalib.kinematics import KEYPOINTS

    T = pose.T_rcm_tip
    mm = 1000.0
    typer.echo(f"{name}")
    typer.echo(f"q = ({', '.join(f'{v:.6g}' for v in values)})  jaw = {jaw:.6g} rad (geometry: {float(pose.jaw):.6g})")
    typer.echo("local/measured_cp = T_rcm_tip (rotation | translation in mm):")
    for r in range(3):
        row = "  ".join(f"{float(v):+.6f}" for v in T[r, :3])
        typer.echo(f"  [{row} | {float(T[r, 3]) * mm:+10.4f} ]")
    typer.echo(f"  quaternion (x, y, z, w): ({', '.join(f'{float(v):+.6f}' for v in quat)})")
    typer.echo("jaw tips (mm, RCM frame):")
    for side, p in zip(("left", "right"), pose.tips):
        typer.echo(f"  {side:<6}{_fmt_mm(p)}")
    typer.echo(f"keypoints (mm, RCM frame; SurgPose ids of {surgpose_arm}):")
    for kp_id, k, p in zip(ids, KEYPOINTS, pose.keypoints):
        typer.echo(f"  {kp_id:>2} {k.name:<12}{_fmt_mm(p)}")


def _fmt_mm(p) -> str:
    """A position in metres as mm columns."""
    return "  ".join(f"{float(v) * 1000.0:+10.4f}" for v in p)
