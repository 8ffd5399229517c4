"""The options every command shares (one definition each) and the parsers of their values.

Not a command module (the leading underscore keeps :func:`surgcalib.cli.load_commands` from treating
it as one). Parse errors are :class:`typer.BadParameter` naming the option and the expected form (exit
code 2). Use the aliases as ``data: DataArg``, ``video: VideoOpt``, ``frames: FramesOpt = None``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Optional

import typer

MASKS_HELP = ("Root of instrument masks laid out as a data root: MASKS/<video:06d>/masks_left/frame{N}.png "
              "(0 background, value = arm number; what detect and segment write with --out MASKS). "
              "Default: the recording's own masks_left/.")

DataArg = Annotated[Path, typer.Argument(
    help="SurgPose-format data root (holds 000000/, 000001/, ...).", metavar="DATA", show_default=False)]
VideoOpt = Annotated[int, typer.Option("--video", help="Trajectory number: DATA/<video:06d>/.")]
VideosOpt = Annotated[str, typer.Option("--videos", help="Trajectory numbers, e.g. 1-4 or 1,3,5-7.")]
FramesOpt = Annotated[Optional[str], typer.Option(
    "--frames", help="Frames as a slice start:stop:step (any part optional, e.g. 0:1000:5); default all.")]
MasksOpt = Annotated[Optional[Path], typer.Option("--masks", help=MASKS_HELP)]
ArmsOpt = Annotated[Optional[str], typer.Option("--arms", help="Comma-separated arms, e.g. PSM1,PSM3 (default: all).")]
ProgressOpt = Annotated[bool, typer.Option("--progress/--no-progress", help="Show progress bars.")]


def out_option(help: str) -> typer.models.OptionInfo:
    """The ``--out`` option with the command's own description of what it writes."""
    return typer.Option("--out", help=help)


def size_option(help: str = "Working image size WxH.") -> typer.models.OptionInfo:
    """The ``--size WxH`` option (parse with :func:`parse_size`)."""
    return typer.Option("--size", help=help)


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """``"640x512"`` -> ``(640, 512)`` (width, height; both positive)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"{option}: expected WxH such as 640x512, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise typer.BadParameter(f"{option}: width and height must be positive, got {text!r}")
    return w, h


def parse_ids(text: str, option: str = "--videos") -> list[int]:
    """``"5-7,30-33"`` -> ``[5, 6, 7, 30, 31, 32, 33]`` (sorted, without repeats; ``"3"`` -> ``[3]``)."""
    out: list[int] = []
    for part in text.replace(" ", "").split(","):
        if not part:
            continue
        try:
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise typer.BadParameter(f"{option}: expected e.g. 0-4 or 5-7,30-33, got {text!r}") from None
    if not out:
        raise typer.BadParameter(f"{option}: no numbers in {text!r}")
    return sorted(set(out))


def parse_arms(text: str | None) -> list[str] | None:
    """``"PSM1, PSM3"`` -> ``["PSM1", "PSM3"]``; None (every arm) stays None."""
    if text is None:
        return None
    arms = [a.strip() for a in text.split(",") if a.strip()]
    if not arms:
        raise typer.BadParameter(f"--arms: no arm in {text!r}")
    return arms


def parse_frames(text: str | None, n: int, option: str = "--frames") -> list[int]:
    """:func:`surgcalib.data.frames.parse_frames` as a list, a bad spec as a usage error."""
    from surgcalib.data.frames import parse_frames as parse
    from surgcalib.errors import ConfigError

    try:
        return parse(text, n, option).tolist()
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from None


def mask_folder(masks: Path | None, video: int, side: str = "left") -> Path | None:
    """The ``masks_<side>/`` folder of ``video`` under a ``--masks`` root (None: the recording's own)."""
    return None if masks is None else masks / f"{video:06d}" / f"masks_{side}"


def right_keypoints_file(keypoints_right: str | None, keypoints: str) -> str | None:
    """The right view's detections: ``--keypoints-right``'s, else a ``keypoints_right.yaml`` beside a
    ``--keypoints .../keypoints_left.yaml`` (what ``detect`` writes; None: the labels' rule)."""
    if keypoints_right is not None or keypoints == "labels":
        return keypoints_right
    left = Path(keypoints)
    right = left.with_name("keypoints_right.yaml")
    return str(right) if left.name == "keypoints_left.yaml" and right.is_file() else None


def right_mask_folder(masks_right: Path | None, masks: Path | None, video: int) -> Path | None:
    """The right view's mask folder: ``--masks-right``'s, else the ``--masks`` root's ``masks_right/`` where
    it has one (None: the recording's own, which the calibration takes only with its own left masks)."""
    if masks_right is not None:
        return mask_folder(masks_right, video, "right")
    folder = mask_folder(masks, video, "right")
    return folder if folder is not None and folder.is_dir() else None


def parse_keypoint_ids(text: str, tips: Sequence[int], option: str = "--ids") -> list[int] | None:
    """``"all"`` -> None (every detected id), ``"tips"`` -> ``tips`` (the recording's jaw-tip ids, e.g.
    ``[4, 5, 11, 12]``), else a list of ids as :func:`parse_ids` reads it (``"3-5,10-12"``)."""
    if text == "all":
        return None
    if text == "tips":
        return list(tips)
    return parse_ids(text, option)
