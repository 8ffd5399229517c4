"""One set of SurgPose reading rules and one working geometry, whichever entry point reads the file.

The three entry points of a keypoint file: the loader (``keypoints_left.yaml`` of the folder),
``calibrate``'s detections (:func:`keypoints_from_file`) and perception (:func:`read_keypoints_yaml`).
"""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
import yaml
from tiny_surgpose import make_scene, write_folder

from surgcalib.calib.sources import keypoints_from_file, mask_reader
from surgcalib.data import WorkingGeometry, load_recording
from surgcalib.data.stereo import StereoCamera
from surgcalib.errors import DataError
from surgcalib.perception.io import read_keypoints_yaml

SIZE = (140, 100)  # working size of a 280x200 scene: every label is resized, then undistorted


@pytest.fixture(scope="module")
def scene():
    return make_scene(n=8)


def _errors(tmp_path, rec, path) -> list[str]:
    """The DataError message of each entry point on ``path`` (the folder's own ``keypoints_left.yaml``)."""
    messages = []
    for read in (lambda: load_recording(tmp_path, 0, size=SIZE, undistort=True),
                 lambda: keypoints_from_file(path, rec), lambda: read_keypoints_yaml(path, rec.n_frames)):
        with pytest.raises(DataError) as info:
            read()
        messages.append(str(info.value))
    return messages


BAD = {
    "id outside the arm tables": (
        lambda lab: lab[3].update({22: [1.0, 2.0]}),
        r"frame 3: keypoint id 22 is not an arm's keypoint id \(expected PSM1 1\.\.7, PSM2 15\.\.21, PSM3 8\.\.14\)"),
    "frame past the video": (lambda lab: lab.update({10: {4: [1.0, 2.0]}}),
                             r"frame 10 is past the video \(expected frames 0\.\.7: the video has 8; up to 2 "
                             r"more are left out\)"),
    "one coordinate": (lambda lab: lab[2].update({4: [1.0]}), r"frame 2, id 4: expected \[x, y\], got \[1\.0\]"),
    "not a mapping": (lambda lab: lab.update({5: [1.0, 2.0]}), r"frame 5: expected a mapping from keypoint id"),
    "id not an integer": (lambda lab: lab[1].update({"tip": [1.0, 2.0]}),
                          r"frame 1 keypoint id key 'tip' is not an integer"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_the_same_bad_file_gives_the_same_error_everywhere(tmp_path, scene, case):
    folder = write_folder(tmp_path, scene, frames="png")
    rec = load_recording(tmp_path, 0, size=SIZE, undistort=True)
    path = folder / "keypoints_left.yaml"
    lab = yaml.safe_load(path.read_text())
    spoil, expected = BAD[case]
    spoil(lab)
    path.write_text(yaml.dump(lab))
    messages = _errors(tmp_path, rec, path)
    assert messages[0] == messages[1] == messages[2]
    assert messages[0].startswith(f"{path}: ")
    assert re.search(expected, messages[0]), messages[0]


@pytest.mark.parametrize("n_images, labelled, dropped", [
    (9, 8, "labels of frame 8 in keypoints_left.yaml"),        # a video frame past the kinematics
    (8, 9, "labels of frames 8..9 in keypoints_left.yaml"),    # labels two frames past the video
])
def test_a_good_file_reads_the_same_everywhere(tmp_path, n_images, labelled, dropped):
    """Labels past the recording (a video frame without kinematics, or up to two frames past the video,
    as a 1001-frame labels file beside a 1000-frame video) are left out by every entry point, reported."""
    scene = make_scene(n=8)
    folder = write_folder(tmp_path, scene, frames="png", n_images=n_images)
    path = folder / "keypoints_left.yaml"
    lab = yaml.safe_load(path.read_text())
    lab[labelled] = {4: [10.0, 20.0]}
    path.write_text(yaml.dump(lab))
    rec = load_recording(tmp_path, 0, size=SIZE, undistort=True)
    assert rec.n_frames == 8 and dropped in " ".join(rec.report.dropped)
    from_file = keypoints_from_file(path, rec)
    np.testing.assert_array_equal(from_file, rec.kp_left)
    native = read_keypoints_yaml(path, n_images)
    if labelled < n_images:
        np.testing.assert_array_equal(native[labelled, 3], [10.0, 20.0])  # kept in the native, video-long array
    np.testing.assert_array_equal(rec.geometry.points(native[:8]), rec.kp_left)


def test_a_mask_of_the_wrong_size_is_the_same_error_everywhere(tmp_path, scene):
    folder = write_folder(tmp_path, scene, frames="png")
    (folder / "masks_left").mkdir()
    cv2.imwrite(str(folder / "masks_left" / "frame2.png"), np.zeros((50, 70), np.uint8))
    rec = load_recording(tmp_path, 0, size=SIZE)
    messages = []
    for read in (lambda: rec.mask(2), lambda: mask_reader(folder / "masks_left", rec)(2)):
        with pytest.raises(DataError) as info:
            read()
        messages.append(str(info.value))
    assert messages[0] == messages[1]
    assert re.search(r"frame2\.png: mask is 70x50, expected the recording's image size 280x200", messages[0])
    assert mask_reader(folder / "masks_left", rec)(3) is None and rec.mask(3) is None


NATIVE = (250, 180)  # <= 256 so that a uint8 mask can hold a pixel's column and row


def _camera(distortion: bool) -> StereoCamera:
    K = np.array([[300.0, 0.0, 124.5], [0.0, 290.0, 89.5], [0.0, 0.0, 1.0]])
    dist = np.array([-0.3, 0.1, 0.001, -0.001, 0.0]) if distortion else np.zeros(5)
    return StereoCamera(K, dist, K.copy(), dist.copy(), np.eye(3), np.array([-0.005, 0.0, 0.0]), NATIVE)


def _sources(geometry: WorkingGeometry) -> np.ndarray:
    """``[H', W', 2]``: the native pixel each working mask pixel came from."""
    u, v = np.meshgrid(np.arange(NATIVE[0], dtype=np.uint8), np.arange(NATIVE[1], dtype=np.uint8))
    return np.stack([geometry.mask(u), geometry.mask(v)], axis=-1).astype(np.float64)


@pytest.mark.parametrize("size", [(160, 128), (97, 61), (500, 360), NATIVE])
def test_a_mask_pixel_and_a_point_at_its_centre_land_on_the_same_working_pixel(size):
    """Down-, up- and anisotropic scales: the point at the centre of the native pixel a working mask pixel
    came from falls in a working pixel taken from that same native pixel."""
    geometry = WorkingGeometry.of(_camera(distortion=True), size, undistort=False)
    src = _sources(geometry)
    q = np.round(geometry.points(src)).astype(int)
    np.testing.assert_array_equal(src[q[..., 1], q[..., 0]], src)


def test_undistorted_mask_pixels_and_points_agree_within_a_pixel():
    """With undistortion (resize, then remap: two nearest-pixel steps of half a pixel) within one working
    pixel, where mapping the points without undistorting them is several pixels off."""
    size = (160, 128)
    geometry = WorkingGeometry.of(_camera(distortion=True), size, undistort=True)
    src = _sources(geometry)
    inner = (src[..., 0] > 0) & (src[..., 0] < NATIVE[0] - 1) & (src[..., 1] > 0) & (src[..., 1] < NATIVE[1] - 1)
    pixel = np.stack(np.meshgrid(np.arange(size[0]), np.arange(size[1])), axis=-1)
    off = np.abs(geometry.points(src) - pixel).max(axis=-1)[inner]
    assert off.max() < 1.0
    plain = WorkingGeometry.of(_camera(distortion=True), size, undistort=False)
    assert np.abs(plain.points(src) - pixel).max(axis=-1)[inner].max() > 4.0


@pytest.mark.parametrize("undistort", [False, True])
def test_a_frame_blob_lands_where_its_point_does(undistort):
    geometry = WorkingGeometry.of(_camera(distortion=True), (160, 128), undistort)
    uv = np.array([200.3, 40.7])  # off-centre: distortion moves it by pixels
    yy, xx = np.mgrid[0 : NATIVE[1], 0 : NATIVE[0]]
    blob = 255.0 * np.exp(-((xx - uv[0]) ** 2 + (yy - uv[1]) ** 2) / (2 * 4.0**2))
    img = geometry.frame(np.repeat(blob[..., None], 3, axis=-1).astype(np.float32), "left")[..., 0]
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    centroid = np.array([(img * xx).sum(), (img * yy).sum()]) / img.sum()
    np.testing.assert_allclose(centroid, geometry.points(uv[None], "left")[0], atol=0.15)
