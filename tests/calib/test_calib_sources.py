"""Detections files and mask folders are mapped exactly like the loader maps the recording's own."""

from __future__ import annotations

import numpy as np
import pytest

from surgcalib.calib.sources import keypoints_from_file, mask_reader
from surgcalib.data import load_recording
from surgcalib.data.frames import parse_frames
from surgcalib.errors import ConfigError, DataError


@pytest.mark.parametrize("size", [(320, 256), (160, 128)])
def test_keypoint_file_and_mask_folder_match_the_loader(twin_recording, size):
    rec = load_recording(twin_recording, 0, size=size, undistort=True)
    folder = twin_recording / "000000"
    kp = keypoints_from_file(folder / "keypoints_left.yaml", rec)
    np.testing.assert_array_equal(np.isnan(kp), np.isnan(rec.kp_left))
    np.testing.assert_allclose(kp, rec.kp_left, atol=1e-6, equal_nan=True)
    read = mask_reader(folder / "masks_left", rec)
    for n in (0, 7, 23):
        np.testing.assert_array_equal(read(n), rec.mask(n))
    assert read(10_000) is None
    with pytest.raises(DataError, match="not found"):
        keypoints_from_file(folder / "nope.yaml", rec)


def test_parse_frames():
    assert parse_frames("0:10:3", 8).tolist() == [0, 3, 6]
    assert parse_frames(None, 3).tolist() == [0, 1, 2]
    assert parse_frames("::4", 9).tolist() == [0, 4, 8]
    assert parse_frames("7", 10).tolist() == [7] and parse_frames("12", 10).tolist() == []
    for bad in ("a:b", "1:2:3:4"):
        with pytest.raises(ConfigError, match="integers"):
            parse_frames(bad, 5)
