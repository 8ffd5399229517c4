"""``import_bag``: a ROS 1 ``.bag`` or a ROS 2 bag (sqlite3 or mcap) as a SurgPose trajectory folder.

Read with ``rosbags`` (pure Python, no ROS install). Topics are found by their dVRK/crtk names
(:mod:`.topics`); the bag is read twice: once for every stamp, the kinematics and the camera infos, once
more for the images that are written. A bag that cannot be read (truncated, unindexed, a message that
does not deserialise) is a :class:`~surgcalib.errors.DataError` naming the bag and the topic.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from surgcalib.data.importers.assemble import write_import
from surgcalib.data.importers.camera import stereo_from_infos
from surgcalib.data.importers.messages import (
    camera_info,
    decode_image,
    joint_positions,
    pose_matrix,
    stamp_ns,
)
from surgcalib.data.importers.source import ImportSource
from surgcalib.data.importers.sync import Stream
from surgcalib.data.importers.topics import TopicMap, find_topics, read_topics_file
from surgcalib.errors import DataError

_JOINTS = {"measured_js": 6, "jaw": 1}


class BagReader:
    """An open bag: its topics' message types and its messages, with errors that name the bag and topic."""

    def __init__(self, path: Path) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.ros2 = path.is_dir() or path.suffix != ".bag"   # a ROS 2 bag is a folder, whatever its name
        store = get_typestore(Stores.ROS2_HUMBLE if self.ros2 else Stores.ROS1_NOETIC)
        if not path.exists():
            raise DataError(f"{path}: bag not found")
        try:
            self._reader = AnyReader([_storage(path)], default_typestore=store)
            self._reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags, sqlite3 and struct errors alike: the bag cannot be opened
            raise DataError(f"{path}: cannot open the bag ({type(exc).__name__}: {exc}); truncated, unindexed "
                            f"or not a ROS bag") from None
        self.types = {c.topic: c.msgtype for c in self._reader.connections}

    def close(self) -> None:
        """Close the bag."""
        self._reader.close()

    def count(self, topics: Iterable[str]) -> int:
        """Messages on ``topics``."""
        wanted = set(topics)
        return sum(c.msgcount for c in self._reader.connections if c.topic in wanted)

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, Any]]:
        """``(topic, message)`` of ``topics`` in the bag's order, deserialised."""
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        it = iter(self._reader.messages(connections=conns))
        topic = ", ".join(sorted(wanted))
        while True:
            try:
                item = next(it, None)
                if item is None:
                    return
                con, _, raw = item
                topic = con.topic
                msg = self._reader.deserialize(raw, con.msgtype)
            except Exception as exc:  # noqa: BLE001 - rosbags, sqlite3 and struct errors alike: bad data
                raise DataError(f"{self.path}: topic {topic}: cannot read a message ({type(exc).__name__}: "
                                f"{exc}); the bag may be truncated") from None
            yield topic, msg


def _storage(path: Path) -> Path:
    """What ``rosbags`` opens for ``path``: the path itself, or for a ROS 2 folder named ``*.bag`` (which
    ``rosbags`` would take for a ROS 1 file) its one storage file."""
    if not (path.is_dir() and path.suffix == ".bag"):
        return path
    files = sorted(path.glob("*.db3")) + sorted(path.glob("*.mcap"))
    return files[0] if len(files) == 1 else path


def _first_pass(reader: BagReader, topic_map: TopicMap, progress: bool) -> tuple[dict, dict, dict, dict]:
    """``(samples, image_stamps, infos, unusable)``: per topic ``[(stamp, value)]``, per side ``[stamp]``, per
    side the first CameraInfo (later ones are not read), per kinematics topic the messages left out for
    holding NaN (a sample the publisher did not have)."""
    roles = topic_map.roles()
    samples: dict[str, list] = {t: [] for t, r in roles.items() if r not in ("image", "camera_info")}
    sides = {c.image: s for s, c in topic_map.cameras() if c.image is not None}
    infos_of = {c.camera_info: s for s, c in topic_map.cameras()}
    stamps: dict[str, list[int]] = {s: [] for s in sides.values()}
    infos: dict[str, Any] = {}
    unusable = {t: 0 for t in samples}
    for topic, msg in tqdm(reader.messages(roles), total=reader.count(roles), desc="read bag", unit="msg",
                           disable=not progress):
        role, where = roles[topic], f"{reader.path}: topic {topic}"
        if role == "image":
            stamps[sides[topic]].append(stamp_ns(msg))
            continue
        if role == "camera_info":
            if infos_of[topic] not in infos:
                infos[infos_of[topic]] = camera_info(msg, where)
            continue
        value = pose_matrix(msg, where) if role == "measured_cp" else joint_positions(msg, _JOINTS[role], where)
        if value is None or not np.isfinite(value).all():
            unusable[topic] += 1
        else:
            samples[topic].append((stamp_ns(msg), value))
    return samples, stamps, infos, unusable


def _streams(reader: BagReader, topic_map: TopicMap, samples: dict, notes: list[str]) -> dict[str, dict[str, Stream]]:
    out: dict[str, dict[str, Stream]] = {}
    for arm, topics in topic_map.arms.items():
        out[arm] = {}
        for role, topic in vars(topics).items():
            if topic is None:
                continue
            if not samples[topic]:
                if role == "jaw":   # optional: a topic a recorder lists without messages is no jaw
                    notes.append(f"topic {topic} ({arm} jaw) has no usable message: no jaw angles for {arm}")
                    continue
                raise DataError(f"{reader.path}: topic {topic} ({arm} {role}) has no usable messages")
            stamps, values = zip(*samples[topic])
            if not any(stamps):
                raise DataError(f"{reader.path}: topic {topic}: every header stamp is 0 (the publisher does not "
                                f"set them); kinematics are paired with the images by header stamp")
            out[arm][role] = Stream.of(stamps, values, pose=role == "measured_cp")
    return out


def read_bag(reader: BagReader, arms: list[str] | None = None, cp: str = "reported",
             topics: str | os.PathLike | None = None, progress: bool = True) -> ImportSource:
    """The :class:`ImportSource` of an open bag (first pass; frames are read on demand)."""
    overrides = None if topics is None else read_topics_file(Path(topics))
    topic_map = find_topics(reader.types, reader.path, arms, cp, overrides)
    samples, stamps, infos, unusable = _first_pass(reader, topic_map, progress)
    notes = [f"topic {t}: {n} message(s) holding NaN left out" for t, n in unusable.items() if n]
    right = topic_map.right
    if right is not None and right.image is not None and not stamps["right"]:
        notes.append(f"topic {right.image} (right images) has no messages: no right video")
        topic_map = replace(topic_map, right=replace(right, image=None))
        del stamps["right"]
    for side, cam in topic_map.cameras():
        if cam.image is not None and not stamps[side]:
            raise DataError(f"{reader.path}: topic {cam.image} ({side} images) has no messages")
        if cam.image is not None and not any(stamps[side]):
            raise DataError(f"{reader.path}: topic {cam.image}: every header stamp is 0 (the publisher does not "
                            f"set them); images are paired with the kinematics by header stamp")
        if side not in infos:
            raise DataError(f"{reader.path}: topic {cam.camera_info} ({side} camera_info) has no messages")
    if "right" not in infos:
        raise DataError(f"{reader.path}: no right camera_info topic: the stereo calibration needs both cameras' "
                        f"infos; name it with --topics (right: {{camera_info: TOPIC}})")
    camera = stereo_from_infos(infos["left"], infos["right"], topic_map.left.rectified,
                               f"{reader.path}: topics {topic_map.left.camera_info}, {_right_info(topic_map)}")
    images = {s: c.image for s, c in topic_map.cameras() if c.image is not None}
    streams = _streams(reader, topic_map, samples, notes)

    def frames(side: str, indices: Iterable[int]) -> Iterator[tuple[int, np.ndarray]]:
        wanted, topic = set(indices), images[side]
        for k, (_, msg) in enumerate(reader.messages([topic])):
            if k in wanted:
                if k >= len(stamps[side]) or stamp_ns(msg) != stamps[side][k]:
                    raise DataError(f"{reader.path}: topic {topic}: image {k} is not the one read before "
                                    f"(the bag's message order changed between two reads)")
                yield k, decode_image(msg, reader.types[topic], f"{reader.path}: topic {topic}")
                wanted.discard(k)
                if not wanted:
                    return

    return ImportSource(
        name=str(reader.path), kind="ros2 bag" if reader.ros2 else "ros1 bag",
        stamps={s: np.asarray(v, dtype=np.int64) for s, v in stamps.items()},
        streams=streams, camera=camera, frames=frames,
        described={"topics": topic_map.to_dict(), "cp": cp, "camera": {
            "from": "camera_info", "rectified_images": topic_map.left.rectified}, "notes": notes})


def _right_info(topic_map: TopicMap) -> str:
    return topic_map.right.camera_info if topic_map.right is not None else "right camera_info"


def import_bag(bag: str | os.PathLike, out: str | os.PathLike, video: int, arms: list[str] | None = None,
               cp: str = "reported", topics: str | os.PathLike | None = None, pairing: str = "nearest",
               tolerance_ms: float = 20.0, progress: bool = True) -> Path:
    """Import a ROS bag as ``OUT/<video:06d>/`` (SurgPose layout, :mod:`.assemble`); returns the folder.

    Args:
        bag: a ROS 1 ``.bag`` file, a ROS 2 bag folder (``metadata.yaml``) or its ``.db3`` / ``.mcap`` file.
        out: data root to write into.
        video: trajectory number of the written folder.
        arms: arms to import (default: every arm found).
        cp: ``"reported"`` (``measured_cp``) or ``"local"`` (``local/measured_cp``) into ``api_cp_data.yaml``.
        topics: a topics file (:mod:`.topics`) overriding what is found by name.
        pairing: ``"nearest"`` or ``"interpolate"`` (:mod:`.sync`).
        tolerance_ms: the largest stamp difference a frame is paired across; frames without one are dropped.
        progress: show progress bars.

    Raises:
        DataError: a bag that cannot be read, a missing topic, a message type a topic cannot have (the
            message names the bag and the topic); ConfigError: bad options or topics file.
    """
    reader = BagReader(Path(bag))
    try:
        source = read_bag(reader, arms, cp, topics, progress)
        return write_import(source, out, video, pairing, tolerance_ms, progress)
    finally:
        reader.close()
