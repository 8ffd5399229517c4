"""The option parsers the commands share (surgcalib.cli._options), and one command using each."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from surgcalib.cli import load_commands
from surgcalib.cli._options import (
    parse_frames,
    parse_ids,
    parse_keypoint_ids,
    parse_size,
    right_keypoints_file,
    right_mask_folder,
)


def test_parse_size():
    assert parse_size("640x512") == (640, 512)
    assert parse_size("1400X986") == (1400, 986)
    for bad in ("640", "640x", "axb", "640x512x3", "0x512", "-1x5"):
        with pytest.raises(typer.BadParameter, match="--size"):
            parse_size(bad)


def test_parse_ids():
    assert parse_ids("5-7,30-33") == [5, 6, 7, 30, 31, 32, 33]
    assert parse_ids("3, 1,3") == [1, 3]
    assert parse_ids("0") == [0]
    for bad in ("7-5", "a", "1-b", "", ","):
        with pytest.raises(typer.BadParameter, match="--images"):
            parse_ids(bad, "--images")


def test_parse_keypoint_ids():
    assert parse_keypoint_ids("all", (4, 5, 18, 19)) is None
    assert parse_keypoint_ids("tips", (4, 5, 18, 19)) == [4, 5, 18, 19]
    assert parse_keypoint_ids("3-5,10", (4, 5, 11, 12)) == [3, 4, 5, 10]
    with pytest.raises(typer.BadParameter, match="--ids"):
        parse_keypoint_ids("tip", (4, 5, 11, 12))


def test_parse_frames():
    assert parse_frames(None, 4) == [0, 1, 2, 3]
    assert parse_frames("", 3) == [0, 1, 2]
    assert parse_frames("0:1000:5", 12) == [0, 5, 10]
    assert parse_frames("2:", 4) == [2, 3]
    assert parse_frames("7", 10) == [7]
    for bad in ("a:b", "1:2:3:4", "0:10:0"):
        with pytest.raises(typer.BadParameter, match="--frames"):
            parse_frames(bad, 10)


def test_commands_report_bad_values_by_option(tmp_path):
    app = load_commands()
    runner = CliRunner()
    res = runner.invoke(app, ["synth", "--out", str(tmp_path / "t"), "--videos", "3-1"])
    assert res.exit_code == 2 and "--videos" in res.output
    res = runner.invoke(app, ["synth", "--out", str(tmp_path / "t"), "--size", "64x"])
    assert res.exit_code == 2 and "WxH" in res.output


def test_right_mask_folder_follows_the_masks_root(tmp_path):
    (tmp_path / "det" / "000003" / "masks_right").mkdir(parents=True)
    (tmp_path / "bare" / "000003" / "masks_left").mkdir(parents=True)
    assert right_mask_folder(None, tmp_path / "det", 3) == tmp_path / "det" / "000003" / "masks_right"
    assert right_mask_folder(None, tmp_path / "bare", 3) is None
    assert right_mask_folder(None, None, 3) is None
    assert right_mask_folder(tmp_path / "r", tmp_path / "det", 3) == tmp_path / "r" / "000003" / "masks_right"


def test_detect_views_need_a_right_video_only_when_asked(monkeypatch):
    import surgcalib.perception.detect as detect
    from surgcalib.errors import DataError

    monkeypatch.setattr(detect, "detect_recording", lambda det, rec, out, side="left", **kw: side)

    class Rec:
        folder = "rec"

        def __init__(self, right):
            self.right = right

        def has_frames(self, side):
            return side == "left" or self.right

    def right(views, rec):
        return detect.detect_views(None, rec, "out", views)[1] is not None

    assert right("auto", Rec(True)) and not right("auto", Rec(False))
    assert not right("left", Rec(True)) and right("stereo", Rec(True))
    with pytest.raises(DataError, match="no right video"):
        right("stereo", Rec(False))



def test_right_keypoints_file_is_the_one_detect_wrote_beside_the_left(tmp_path):
    left = tmp_path / "det" / "000000" / "keypoints_left.yaml"
    left.parent.mkdir(parents=True)
    left.write_text("{}")
    assert right_keypoints_file(None, str(left)) is None  # detect --views left: no right file
    (left.parent / "keypoints_right.yaml").write_text("{}")
    assert right_keypoints_file(None, str(left)) == str(left.parent / "keypoints_right.yaml")
    assert right_keypoints_file(None, "labels") is None
    assert right_keypoints_file("r.yaml", str(left)) == "r.yaml"
    other = tmp_path / "mine.yaml"
    assert right_keypoints_file(None, str(other)) is None
