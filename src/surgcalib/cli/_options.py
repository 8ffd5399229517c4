"""Parsers of the option values the commands share (image sizes, lists of videos, frame slices).

Not a command module (the leading underscore keeps :func:`surgcalib.cli.load_commands` from treating
it as one). Errors are :class:`typer.BadParameter` naming the option and the expected form.
"""

from __future__ import annotations

import typer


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


def parse_frames(text: str | None, n: int, option: str = "--frames") -> list[int]:
    """:func:`surgcalib.data.frames.parse_frames` as a list, a bad spec as a usage error."""
    from surgcalib.data.frames import parse_frames as parse
    from surgcalib.errors import ConfigError

    try:
        return parse(text, n, option).tolist()
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from None


def parse_keypoint_ids(text: str, option: str = "--ids") -> list[int] | None:
    """``"all"`` -> None (every detected id), ``"tips"`` -> the jaw tips ``[4, 5, 11, 12]``, else a list of
    ids as :func:`parse_ids` reads it (``"3-5,10-12"``)."""
    if text == "all":
        return None
    if text == "tips":
        from surgcalib.perception.layout import TIP_IDS

        return [i for pair in TIP_IDS for i in pair]
    return parse_ids(text, option)
