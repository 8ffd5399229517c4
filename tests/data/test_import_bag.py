"""``surgcalib import`` of ROS bags: a tiny twin written as ROS 1 / ROS 2 bags with ``rosbags`` imports to
the same joints, poses, jaw and cameras as the original folder and calibrates to the same T_cam_base.

The bags are written as a dVRK session writes them: kinematics at twice the video rate on their own
topics, receive times later than (and not in the order of) the header stamps, compressed images, both
camera infos. ``load_recording`` still needs ``keypoints_left.yaml``, so the tests copy the original's
label files into the imported folder (an imported recording has none).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from surgcalib.data import load_recording
from surgcalib.data.importers import import_bag
from surgcalib.data.surgpose import read_kinematics
from surgcalib.data.video import VideoSource
from surgcalib.errors import ConfigError, DataError

ARMS = ("PSM1", "PSM3")
T0_NS = 1_700_000_000 * 10**9
#: The base frame the bag's measured_cp carries: local/measured_cp = inv(BASE) @ measured_cp.
BASE = np.array([[0.0, -1, 0, 0.05], [1, 0, 0, -0.02], [0, 0, 1, 0.1], [0, 0, 0, 1]])


@pytest.fixture(scope="module")
def original(tmp_path_factory) -> Path:
    """A twin folder ``orig/000000`` (12 frames at 6 fps, 160x128)."""
    from surgcalib.data.synth import write_twin

    root = tmp_path_factory.mktemp("orig")
    write_twin(root, videos=[0], frames=12, size=(160, 128), fps=6.0, seed=0, progress=False, threads=1)
    return root


def camera_infos(rec) -> dict[str, dict]:
    """Both cameras' ``camera_info`` values of a recording's raw stereo pair (OpenCV's rectification)."""
    c = rec.raw_camera
    R1, R2, P1, P2, *_ = cv2.stereoRectify(c.K_left, c.dist_left, c.K_right, c.dist_right, c.size, c.R, c.T.reshape(3, 1),
                                           alpha=0)
    return {"left": {"K": c.K_left, "D": c.dist_left, "R": R1, "P": P1, "size": c.size},
            "right": {"K": c.K_right, "D": c.dist_right, "R": R2, "P": P2, "size": c.size}}


def samples(rec, arm: str, dt_ns: int) -> list[tuple[int, np.ndarray, np.ndarray, float]]:
    """``(stamp, q, T, jaw)`` at twice the video rate: each frame's own sample and one half-way to the next."""
    q, cp, jaw = rec.raw_joints[arm], rec.raw_cp[arm], rec.raw_jaw[arm]
    out = []
    for k in range(len(q)):
        out.append((T0_NS + k * dt_ns, q[k], cp[k], float(jaw[k])))
        if k + 1 < len(q):
            T = cp[k].copy()
            T[:3, 3] = 0.5 * (cp[k, :3, 3] + cp[k + 1, :3, 3])
            out.append((T0_NS + k * dt_ns + dt_ns // 2, 0.5 * (q[k] + q[k + 1]), T, 0.5 * (jaw[k] + jaw[k + 1])))
    return out


class BagWriter:
    """Writes the messages of one recording into a ROS 1 or ROS 2 bag (``rosbags`` writers)."""

    def __init__(self, path: Path, ros: str) -> None:
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = ros == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            self.writer = Writer1(path)
        else:
            plugin = StoragePlugin.MCAP if ros == "ros2-mcap" else StoragePlugin.SQLITE3
            self.writer = Writer2(path, version=9, storage_plugin=plugin)
        self.writer.open()
        self.conns: dict[str, object] = {}
        self.queue: list[tuple[int, str, object]] = []
        self.rng = np.random.default_rng(0)

    def T(self, name: str):
        return self.ts.types[name]

    def header(self, stamp: int, frame: str = ""):
        Time = self.T("builtin_interfaces/msg/Time")
        t = Time(sec=stamp // 10**9, nanosec=stamp % 10**9)
        return self.T("std_msgs/msg/Header")(**({"seq": 0} if self.ros1 else {}), stamp=t, frame_id=frame)

    def add(self, topic: str, msg, stamp: int) -> None:
        """Queue ``msg``; it is received 0-4 ms after its stamp (so receive order differs from stamp order)."""
        self.queue.append((stamp + int(self.rng.integers(0, 4_000_000)), topic, msg))

    def declare(self, topic: str, msgtype: str) -> None:
        """List ``topic`` in the bag without writing a message on it (as ``ros2 bag record -a`` does)."""
        self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)

    def close(self) -> None:
        for t, topic, msg in sorted(self.queue, key=lambda x: x[0]):
            if topic not in self.conns:
                self.conns[topic] = self.writer.add_connection(topic, msg.__msgtype__, typestore=self.ts)
            ser = self.ts.serialize_ros1 if self.ros1 else self.ts.serialize_cdr
            self.writer.write(self.conns[topic], t, ser(msg, msg.__msgtype__))
        self.writer.close()

    def joint_state(self, stamp: int, values) -> object:
        empty = np.zeros(0)
        return self.T("sensor_msgs/msg/JointState")(header=self.header(stamp), name=[f"j{i}" for i in range(len(values))],
                                                    position=np.asarray(values, float), velocity=empty, effort=empty)

    def pose(self, stamp: int, T: np.ndarray) -> object:
        g = "geometry_msgs/msg/"
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        pose = self.T(g + "Pose")(position=self.T(g + "Point")(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                                  orientation=self.T(g + "Quaternion")(x=x, y=y, z=z, w=w))
        return self.T(g + "PoseStamped")(header=self.header(stamp, "ECM"), pose=pose)

    def compressed(self, stamp: int, rgb: np.ndarray, fmt: str) -> object:
        _, buf = cv2.imencode(f".{fmt}", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        return self.T("sensor_msgs/msg/CompressedImage")(header=self.header(stamp), format=fmt,
                                                         data=np.frombuffer(buf.tobytes(), np.uint8))

    def info(self, stamp: int, c: dict) -> object:
        names = ("k", "d", "r", "p") if not self.ros1 else ("K", "D", "R", "P")
        values = dict(zip(names, (c["K"].reshape(-1), np.asarray(c["D"], float), c["R"].reshape(-1),
                                  c["P"].reshape(-1))))
        roi = self.T("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return self.T("sensor_msgs/msg/CameraInfo")(header=self.header(stamp), height=c["size"][1], width=c["size"][0],
                                                    distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi,
                                                    **values)


def write_bag(path: Path, folder_root: Path, ros: str, skip=lambda topic, k: False, fmt: str = "jpg",
              info_size: tuple[int, int] | None = None, edit=None, declare: dict[str, str] | None = None) -> Path:
    """The twin video 0 of ``folder_root`` as a dVRK-style bag; ``skip(topic, k)`` leaves messages out,
    ``edit(topic, k, msg)`` changes one (returns it), ``declare`` lists more topics without messages."""
    rec = load_recording(folder_root, 0, size=None)
    dt = round(1e9 / 6.0)
    w = BagWriter(path, ros)

    def add(topic: str, k: int, msg, t: int) -> None:
        if not skip(topic, k):
            w.add(topic, msg if edit is None else edit(topic, k, msg), t)

    for arm in ARMS:
        for k, (t, q, T, jaw) in enumerate(samples(rec, arm, dt)):
            for topic, msg in ((f"/{arm}/measured_js", w.joint_state(t, q)), (f"/{arm}/measured_cp", w.pose(t, T)),
                               (f"/{arm}/local/measured_cp", w.pose(t, np.linalg.inv(BASE) @ T)),
                               (f"/{arm}/jaw/measured_js", w.joint_state(t, [jaw]))):
                add(topic, k, msg, t)
    infos = camera_infos(rec)
    for side in ("left", "right"):
        src = VideoSource(rec.folder / "regular" / f"{side}_video.mp4")
        info = dict(infos[side], size=info_size or infos[side]["size"])
        for n in range(rec.n_frames):
            t = T0_NS + n * dt
            add(f"/jhu_daVinci/{side}/image_raw/compressed", n, w.compressed(t, np.array(src.frame(n)), fmt), t)
            add(f"/jhu_daVinci/{side}/camera_info", n, w.info(t, info), t)
        src.close()
    for topic, msgtype in (declare or {}).items():
        w.declare(topic, msgtype)
    w.close()
    rec.close()
    return path


def with_labels(imported: Path, original: Path) -> Path:
    """Copy the original's label files into an imported folder (the loader still needs keypoints_left.yaml)."""
    for name in ("keypoints_left.yaml", "keypoints_right.yaml"):
        shutil.copy(original / "000000" / name, imported / name)
    return imported


def assert_same_recording(imported_root: Path, original_root: Path) -> None:
    a, b = load_recording(imported_root, 0, size=None), load_recording(original_root, 0, size=None)
    assert a.n_frames == b.n_frames and a.arms == b.arms
    for arm in ARMS:
        np.testing.assert_allclose(a.joints[arm], b.joints[arm], atol=1e-6)
        np.testing.assert_allclose(a.cp[arm], b.cp[arm], atol=1e-6)
        np.testing.assert_allclose(a.jaw[arm], b.jaw[arm], atol=1e-6)
    for name in ("K_left", "dist_left", "K_right", "dist_right", "R", "T"):
        np.testing.assert_allclose(getattr(a.raw_camera, name), getattr(b.raw_camera, name), atol=1e-6, err_msg=name)
    diff = np.abs(a.frame(5).astype(float) - b.frame(5).astype(float)).mean()
    assert diff < 8.0, diff  # the images went through JPEG/PNG and mp4 again
    a.close()
    b.close()


@pytest.mark.parametrize("ros, fmt, pairing", [("ros1", "jpg", "nearest"), ("ros2", "png", "interpolate"),
                                               ("ros2-mcap", "jpg", "nearest")])
def test_bag_imports_to_the_original_recording(original, tmp_path, ros, fmt, pairing):
    bag = write_bag(tmp_path / ("rec.bag" if ros == "ros1" else "rec"), original, ros, fmt=fmt)
    folder = import_bag(bag, tmp_path / "out", 0, pairing=pairing, progress=False)
    assert folder == tmp_path / "out" / "000000"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000000"]  # no staging folder left
    with_labels(folder, original)
    assert_same_recording(tmp_path / "out", original)
    info = json.loads((folder / "import.json").read_text())
    assert info["pairing"]["mode"] == pairing and info["kind"] == ("ros1 bag" if ros == "ros1" else "ros2 bag")
    assert info["topics"]["arms"]["PSM1"] == {"measured_js": "/PSM1/measured_js", "jaw": "/PSM1/jaw/measured_js",
                                              "measured_cp": "/PSM1/measured_cp"}
    assert info["topics"]["left"]["image"] == "/jhu_daVinci/left/image_raw/compressed"
    assert info["frames"]["written"] == 12 and info["frames"]["dropped"]["total"] == 0
    assert info["streams"]["PSM1"]["measured_js"]["rate_hz"] == pytest.approx(12.0, rel=1e-6)
    assert info["images"]["left"]["rate_hz"] == pytest.approx(6.0, rel=1e-6)
    assert np.allclose(info["offsets_ms"]["PSM3"]["measured_cp"], 0.0)


def test_imported_bag_calibrates_like_the_original(original, tmp_path):
    import surgcalib

    bag = write_bag(tmp_path / "rec.bag", original, "ros1")
    with_labels(import_bag(bag, tmp_path / "out", 0, progress=False), original)
    cal_a = surgcalib.calibrate(tmp_path / "out", video=0, out=tmp_path / "cal_a", method="pnp-kabsch")
    cal_b = surgcalib.calibrate(original, video=0, out=tmp_path / "cal_b", method="pnp-kabsch")
    for arm in ARMS:
        np.testing.assert_allclose(cal_a.arms[arm].T_cam_base, cal_b.arms[arm].T_cam_base, atol=1e-6)


def test_frames_without_kinematics_are_dropped_and_counted(original, tmp_path):
    # PSM3's joints are missing around frames 4 and 5 (samples 7..11 at twice the video rate)
    bag = write_bag(tmp_path / "rec.bag", original, "ros1", skip=lambda t, k: t == "/PSM3/measured_js" and 7 <= k <= 11)
    folder = import_bag(bag, tmp_path / "out", 0, tolerance_ms=20, progress=False)
    info = json.loads((folder / "import.json").read_text())
    assert info["frames"]["written"] == 10 and info["frames"]["dropped"]["total"] == 2
    assert info["frames"]["dropped"]["no PSM3 measured_js within the tolerance"] == 2
    assert info["source_index"]["left"] == [0, 1, 2, 3, 6, 7, 8, 9, 10, 11]
    kept = info["source_index"]["left"]
    imported, orig = read_kinematics(folder), read_kinematics(original / "000000")
    assert imported.n_samples == 10 and VideoSource(folder / "regular" / "left_video.mp4").n_frames == 10
    for arm in ARMS:
        np.testing.assert_allclose(imported.jp[arm], orig.jp[arm][kept], atol=1e-12)
        np.testing.assert_allclose(imported.cp[arm], orig.cp[arm][kept], atol=1e-12)


def test_local_poses_with_cp_local(original, tmp_path):
    bag = write_bag(tmp_path / "rec.bag", original, "ros1")
    folder = import_bag(bag, tmp_path / "out", 0, cp="local", progress=False)
    info = json.loads((folder / "import.json").read_text())
    assert info["cp"] == "local" and info["topics"]["arms"]["PSM3"]["measured_cp"] == "/PSM3/local/measured_cp"
    imported, orig = read_kinematics(folder), read_kinematics(original / "000000")
    for arm in ARMS:
        np.testing.assert_allclose(BASE @ imported.cp[arm], orig.cp[arm], atol=1e-9)


@pytest.mark.parametrize("ros", ["ros1", "ros2", "ros2-mcap"])
def test_truncated_bag_names_the_bag(original, tmp_path, ros):
    bag = write_bag(tmp_path / ("cut.bag" if ros == "ros1" else "cut"), original, ros)
    storage = bag if ros == "ros1" else next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
    data = storage.read_bytes()
    storage.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=f"{bag}: cannot open the bag"):
        import_bag(bag, tmp_path / "out", 0, progress=False)
    assert not (tmp_path / "out").exists()


def test_missing_and_mistyped_topics_name_the_bag_and_topic(original, tmp_path):
    bag = write_bag(tmp_path / "rec.bag", original, "ros1", skip=lambda t, k: t.endswith("left/image_raw/compressed"))
    with pytest.raises(DataError, match=r"rec.bag: no left image topic"):
        import_bag(bag, tmp_path / "out", 0, progress=False)
    topics = tmp_path / "topics.yaml"
    topics.write_text("arms: {PSM2: {measured_js: /PSM2/measured_js, measured_cp: /PSM2/measured_cp}}\n")
    bag = write_bag(tmp_path / "ok.bag", original, "ros1")
    with pytest.raises(DataError, match=r"ok.bag: topic /PSM2/measured_js \(PSM2 measured_js\) not in the bag"):
        import_bag(bag, tmp_path / "out", 0, topics=topics, progress=False)
    topics.write_text("arms: {PSM1: {measured_js: /PSM1/measured_cp}}\n")
    with pytest.raises(DataError, match=r"ok.bag: topic /PSM1/measured_cp has message type geometry_msgs/msg/PoseStamped"):
        import_bag(bag, tmp_path / "out", 0, topics=topics, progress=False)
    topics.write_text("cameras: {}\n")
    with pytest.raises(ConfigError, match="topics.yaml"):
        import_bag(bag, tmp_path / "out", 0, topics=topics, progress=False)


def test_a_failed_import_leaves_no_folder(original, tmp_path):
    bag = write_bag(tmp_path / "rec.bag", original, "ros1", info_size=(200, 100))  # images are 160x128
    with pytest.raises(DataError, match="is 160x128 but the camera calibration is 200x100"):
        import_bag(bag, tmp_path / "out", 0, progress=False)
    assert not (tmp_path / "out").exists()  # neither the trajectory nor the root this import made
    (tmp_path / "root").mkdir()
    (tmp_path / "root" / "notes.txt").write_text("kept")
    with pytest.raises(DataError):
        import_bag(bag, tmp_path / "root", 0, progress=False)
    assert [p.name for p in (tmp_path / "root").iterdir()] == ["notes.txt"]


def test_the_command_imports_and_reports_errors(original, tmp_path):
    from surgcalib.cli import load_commands

    bag = write_bag(tmp_path / "rec.bag", original, "ros1")
    runner = CliRunner()
    r = runner.invoke(load_commands(), ["import", str(bag), "--out", str(tmp_path / "out"), "--video", "3",
                                        "--arms", "PSM1", "--pairing", "interpolate", "--no-progress"])
    assert r.exit_code == 0, r.output
    info = json.loads((tmp_path / "out" / "000003" / "import.json").read_text())
    assert list(info["topics"]["arms"]) == ["PSM1"] and info["pairing"]["mode"] == "interpolate"
    r = runner.invoke(load_commands(), ["import", str(bag), "--out", str(tmp_path / "out"), "--video", "3"])
    assert r.exit_code == 2 and "000003 exists" in r.output
    r = runner.invoke(load_commands(), ["import", str(tmp_path / "none.bag"), "--out", str(tmp_path / "o"),
                                        "--video", "0"])
    assert r.exit_code == 1 and "none.bag: bag not found" in r.output


def test_a_bag_without_right_images_reads_the_right_camera_info(original, tmp_path):
    """No right images (the right camera_info only): imported left-only, the stereo ini from both infos."""
    bag = write_bag(tmp_path / "rec.bag", original, "ros1", skip=lambda t, k: t.endswith("right/image_raw/compressed"))
    folder = import_bag(bag, tmp_path / "out", 0, progress=False)
    info = json.loads((folder / "import.json").read_text())
    assert info["topics"]["right"] == {"image": None, "camera_info": "/jhu_daVinci/right/camera_info",
                                       "rectified": False}
    assert not (folder / "regular" / "right_video.mp4").exists() and "right" not in info["images"]
    rec, orig = load_recording(tmp_path / "out", 0, size=None), load_recording(original, 0, size=None)
    np.testing.assert_allclose(rec.camera.T, orig.camera.T, atol=1e-9)


def test_listed_topics_without_messages_are_not_fatal(original, tmp_path):
    """A ROS 2 bag recorded with -a lists topics that never had a message: an empty jaw topic is no jaw,
    an empty right image topic no right video; both are noted in import.json."""
    bag = write_bag(tmp_path / "rec", original, "ros2",
                    skip=lambda t, k: t == "/PSM1/jaw/measured_js" or t.endswith("right/image_raw/compressed"),
                    declare={"/PSM1/jaw/measured_js": "sensor_msgs/msg/JointState",
                             "/jhu_daVinci/right/image_raw/compressed": "sensor_msgs/msg/CompressedImage"})
    folder = import_bag(bag, tmp_path / "out", 0, progress=False)
    notes = json.loads((folder / "import.json").read_text())["notes"]
    assert any("/PSM1/jaw/measured_js (PSM1 jaw) has no usable message" in n for n in notes)
    assert any("right images) has no messages: no right video" in n for n in notes)
    rec = load_recording(tmp_path / "out", 0, size=None)
    assert rec.raw_jaw["PSM1"] is None and rec.raw_jaw["PSM3"] is not None


def test_nan_samples_and_later_camera_infos(original, tmp_path):
    """A joint message holding NaN is left out (its frame then has no sample within the tolerance) and
    counted; a later camera_info without a calibration (K = 0) is not read: the first one is used."""
    def edit(topic, k, msg):
        if topic == "/PSM3/measured_js" and k == 8:
            msg.position = np.full(6, np.nan)
        if topic.endswith("right/camera_info") and k > 0:
            setattr(msg, "k" if hasattr(msg, "k") else "K", np.zeros(9))   # the camera node without its calibration
        return msg

    bag = write_bag(tmp_path / "rec.bag", original, "ros1", edit=edit)
    folder = import_bag(bag, tmp_path / "out", 0, tolerance_ms=20, progress=False)
    info = json.loads((folder / "import.json").read_text())
    assert "topic /PSM3/measured_js: 1 message(s) holding NaN left out" in info["notes"]
    assert info["frames"]["dropped"]["no PSM3 measured_js within the tolerance"] == 1
    assert np.isfinite(read_kinematics(folder).jp["PSM3"]).all()


def test_a_zero_quaternion_names_the_bag_and_topic(original, tmp_path):
    def edit(topic, k, msg):
        if topic == "/PSM1/measured_cp" and k == 3:
            q = msg.pose.orientation
            q.x = q.y = q.z = q.w = 0.0
        return msg

    bag = write_bag(tmp_path / "rec.bag", original, "ros1", edit=edit)
    with pytest.raises(DataError, match=r"rec\.bag: topic /PSM1/measured_cp: a pose with a zero quaternion"):
        import_bag(bag, tmp_path / "out", 0, progress=False)


def test_a_ros2_bag_folder_named_dot_bag_and_arms_that_are_not_instruments(original, tmp_path):
    bag = write_bag(tmp_path / "session.bag", original, "ros2")   # a ROS 2 folder whose name ends in .bag
    assert bag.is_dir()
    folder = import_bag(bag, tmp_path / "out", 0, progress=False)
    assert json.loads((folder / "import.json").read_text())["kind"] == "ros2 bag"
    with pytest.raises(ConfigError, match="--arms / --topics: ECM not an instrument arm"):
        import_bag(bag, tmp_path / "out2", 0, arms=["ECM"], progress=False)
