"""The importer's parts on their own: stamp pairing, topic discovery, raw images, rectified camera infos."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgcalib.data.importers.camera import stereo_from_infos
from surgcalib.data.importers.messages import CameraInfo, decode_image
from surgcalib.data.importers.sync import Stream, pair_stream
from surgcalib.data.importers.topics import find_topics
from surgcalib.errors import ConfigError, DataError

MS = 1_000_000
JS, POSE = "sensor_msgs/msg/JointState", "geometry_msgs/msg/PoseStamped"
IMG, INFO = "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo"


def test_streams_are_sorted_and_repeated_stamps_dropped():
    s = Stream.of([30, 10, 20, 10], [[3.0], [1.0], [2.0], [9.0]])
    assert s.stamps.tolist() == [10, 20, 30] and s.values[:, 0].tolist() == [1.0, 2.0, 3.0] and s.duplicates == 1


def test_nearest_takes_the_closest_sample_within_the_tolerance():
    s = Stream.of(np.array([0, 10, 20]) * MS, [[0.0], [1.0], [2.0]])
    p = pair_stream(s, np.array([4, 6, 26, 40]) * MS, "nearest", 8 * MS)
    assert p.ok.tolist() == [True, True, True, False]
    assert p.values[:3, 0].tolist() == [0.0, 1.0, 2.0] and p.offset_ms[:3].tolist() == [-4.0, 4.0, -6.0]
    assert np.isnan(p.values[3, 0])


def test_interpolate_blends_joints_linearly_and_rotations_by_slerp():
    T0, T1 = np.eye(4), np.eye(4)
    T1[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T1[:3, 3] = (0.02, 0.0, -0.01)
    poses = Stream.of([0, 10 * MS], [T0, T1], pose=True)
    joints = Stream.of([0, 10 * MS], [[0.0, 1.0], [1.0, 3.0]])
    t = np.array([0, 5, 7, 15]) * MS
    p, q = pair_stream(poses, t, "interpolate", 6 * MS), pair_stream(joints, t, "interpolate", 6 * MS)
    assert p.ok.tolist() == [True, True, False, False] and q.ok.tolist() == p.ok.tolist()
    np.testing.assert_allclose(p.values[0], T0)
    angle = Rotation.from_matrix(p.values[1, :3, :3]).as_euler("xyz", degrees=True)
    np.testing.assert_allclose(angle, [0.0, 0.0, 45.0], atol=1e-9)
    np.testing.assert_allclose(p.values[1, :3, 3], [0.01, 0.0, -0.005])
    np.testing.assert_allclose(q.values[1], [0.5, 2.0])
    wide = pair_stream(joints, t, "interpolate", 10 * MS)
    np.testing.assert_allclose(wide.values[2], [0.7, 2.4])  # 7 ms: 3 ms from the next sample, 7 from the last
    assert wide.offset_ms[2] == 3.0
    with pytest.raises(ConfigError, match="--pairing"):
        pair_stream(joints, t, "linear", MS)


def test_topics_are_found_by_their_dvrk_names():
    types = {"/PSM1/measured_js": JS, "/PSM1/jaw/measured_js": JS, "/PSM1/measured_cp": POSE,
             "/PSM1/local/measured_cp": POSE, "/SUJ/PSM1/measured_js": JS, "/SUJ/PSM1/measured_cp": POSE,
             "/dvrk/PSM2/measured_js": JS, "/dvrk/PSM2/local/measured_cp": POSE, "/dvrk/PSM2/measured_cp": POSE,
             "/cam/left/image_raw/compressed": IMG, "/cam/left/image_raw": "sensor_msgs/msg/Image",
             "/cam/left/camera_info": INFO, "/cam/right/image_rect_color": "sensor_msgs/msg/Image",
             "/cam/right/image_raw/compressed": IMG, "/cam/right/camera_info": INFO}
    m = find_topics(types, "x.bag", cp="local")
    assert sorted(m.arms) == ["PSM1", "PSM2"]
    assert m.arms["PSM1"].measured_cp == "/PSM1/local/measured_cp" and m.arms["PSM2"].jaw is None
    assert m.arms["PSM2"].measured_js == "/dvrk/PSM2/measured_js"
    assert m.left.image == "/cam/left/image_raw" and not m.left.rectified
    assert m.right.image == "/cam/right/image_raw/compressed" and not m.right.rectified
    only_rect = {k: v for k, v in types.items() if k != "/cam/right/image_raw/compressed"}
    with pytest.raises(DataError, match="x.bag: the left images are raw but the right ones rectified"):
        find_topics(only_rect, "x.bag")
    assert find_topics(types, "x.bag", arms=["PSM1"]).arms["PSM1"].measured_cp == "/PSM1/measured_cp"
    types["/other/PSM1/measured_js"] = JS
    with pytest.raises(DataError, match="x.bag: PSM1 appears in several namespaces"):
        find_topics(types, "x.bag")
    types |= {"/PSM3/measured_js": "std_msgs/msg/String", "/PSM3/measured_cp": POSE}
    with pytest.raises(DataError, match="topic /PSM3/measured_js has message type std_msgs/msg/String"):
        find_topics(types, "x.bag", arms=["PSM3"])


def test_raw_images_of_every_common_encoding_decode_to_rgb():
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    bgr = rgb[..., ::-1]
    padded = np.zeros((2, 12), np.uint8)  # rows padded to 12 bytes
    padded[:, :9] = bgr.reshape(2, 9)
    msg = SimpleNamespace(encoding="bgr8", height=2, width=3, step=12, data=padded.reshape(-1))
    np.testing.assert_array_equal(decode_image(msg, "sensor_msgs/msg/Image", "t"), rgb)
    mono = SimpleNamespace(encoding="mono8", height=2, width=3, step=3, data=rgb[..., 0].reshape(-1))
    np.testing.assert_array_equal(decode_image(mono, "sensor_msgs/msg/Image", "t"), np.repeat(rgb[..., :1], 3, -1))
    with pytest.raises(DataError, match="t: image encoding '16UC1' is not supported"):
        decode_image(SimpleNamespace(encoding="16UC1", height=2, width=3, step=6, data=np.zeros(12, np.uint8)),
                     "sensor_msgs/msg/Image", "t")


def test_rectified_images_get_the_projection_and_the_baseline():
    P1 = np.array([[500.0, 0, 320, 0], [0, 500, 256, 0], [0, 0, 1, 0]])
    P2 = P1.copy()
    P2[0, 3] = -500.0 * 0.005
    info = lambda P: CameraInfo((640, 512), np.eye(3) * 400, np.zeros(8), np.eye(3), P, "plumb_bob")  # noqa: E731
    cam = stereo_from_infos(info(P1), info(P2), rectified=True, where="x")
    np.testing.assert_allclose(cam.K_left, P1[:, :3])
    np.testing.assert_allclose(cam.T, [-0.005, 0, 0]) and np.testing.assert_allclose(cam.R, np.eye(3))
    assert not cam.dist_left.any()
    with pytest.raises(DataError, match="no stereo calibration"):
        stereo_from_infos(info(P1), info(P1), rectified=False, where="x")


def test_camera_info_rotation_rounded_by_its_writer_is_accepted_and_orthonormalised():
    """A rectification R written to 5 decimals (as calibration files round it) loads as the nearest
    rotation; one that is not a rotation is still an error."""
    from surgcalib.data.importers.messages import camera_info_arrays

    K, P = [800, 0, 320, 0, 800, 256, 0, 0, 1], [800, 0, 320, 0, 0, 800, 256, 0, 0, 0, 1, 0]
    R = Rotation.from_rotvec([0.01, -0.02, 0.03]).as_matrix()
    info = camera_info_arrays((640, 512), K, [0.1, 0, 0, 0, 0], np.round(R, 5).ravel(), P, "plumb_bob", "cam.yaml")
    assert np.allclose(info.R @ info.R.T, np.eye(3), atol=1e-12) and np.allclose(info.R, R, atol=1e-5)
    with pytest.raises(DataError, match="cam.yaml: camera info R is not a rotation"):
        camera_info_arrays((640, 512), K, [0.1, 0, 0, 0, 0], (1.01 * R).ravel(), P, "plumb_bob", "cam.yaml")


def test_compressed_bayer_is_demosaiced_like_the_raw_mosaic():
    """compressed_image_transport compresses a Bayer image as its one-channel mosaic and says so in
    ``format``: it decodes to the colours of the raw message, not a grey mosaic; an empty one is an error."""
    import cv2

    mosaic = np.zeros((8, 8), np.uint8)
    mosaic[0::2, 0::2] = 200                       # RGGB: the red sites of a pure red image
    raw = SimpleNamespace(encoding="bayer_rggb8", height=8, width=8, step=8, data=mosaic.reshape(-1))
    expected = decode_image(raw, "sensor_msgs/msg/Image", "t")
    png = cv2.imencode(".png", mosaic)[1].reshape(-1)
    msg = SimpleNamespace(format="bayer_rggb8; png compressed ", data=png)
    got = decode_image(msg, "sensor_msgs/msg/CompressedImage", "t")
    np.testing.assert_array_equal(got, expected)
    assert got[4, 4, 0] > 100 and got[4, 4, 1] < 50      # red, not grey
    with pytest.raises(DataError, match="t: cannot decode a compressed image"):
        decode_image(SimpleNamespace(format="jpeg", data=np.zeros(0, np.uint8)), "sensor_msgs/msg/CompressedImage", "t")


def test_joint_states_named_in_another_order_are_put_in_the_dvrk_order():
    from surgcalib.data.importers.messages import PSM_JOINT_NAMES, joint_positions

    q = np.arange(6) * 0.1
    order = [4, 0, 5, 2, 1, 3]
    msg = SimpleNamespace(name=[PSM_JOINT_NAMES[i] for i in order], position=q[order])
    np.testing.assert_allclose(joint_positions(msg, 6, "t"), q)
    anon = SimpleNamespace(name=[f"j{i}" for i in range(6)], position=q[order])   # other names: as they come
    np.testing.assert_allclose(joint_positions(anon, 6, "t"), q[order])
