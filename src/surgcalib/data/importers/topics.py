"""Which topics of a bag hold what: dVRK/crtk names found without options, ``--topics FILE`` overrides.

Found by name (any namespace before the arm or the camera side; set-up-joint topics ``/SUJ/...`` are
not arms):

- per arm ``ARM`` (``PSM1``, ``PSM2``, ...): ``.../ARM/measured_js`` (q1..q6), ``.../ARM/jaw/measured_js``
  (optional), and ``.../ARM/measured_cp`` (``cp="reported"``) or ``.../ARM/local/measured_cp``
  (``cp="local"``).
- per camera side: ``.../left/image_raw``, ``.../left/image_rect_color``, ``.../left/image_rect`` (each
  also ``/compressed``; raw images preferred, uncompressed before compressed), and the
  ``.../left/camera_info`` of the same namespace; the same for ``right`` (the right images optional: without
  them the right ``camera_info`` of the left images' namespace is still read, for the stereo calibration).

The override file (JSON or YAML) gives any of these explicitly::

    arms: {PSM2: {measured_js: /PSM2/measured_js, jaw: /PSM2/jaw/measured_js, measured_cp: /PSM2/measured_cp}}
    left: {image: /cam/left/image_raw/compressed, camera_info: /cam/left/camera_info}
    right: {image: ..., camera_info: ...}

Arms named there are imported besides (or instead of) the discovered ones; a field not given is found
by name. Two optional topics can be switched off with ``null``: an arm's ``jaw: null`` and
``right: {image: null}`` (the right camera_info alone).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from surgcalib.arms import ARMS
from surgcalib.data.importers.messages import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    IMAGE,
    JOINT_STATE,
    POSE_STAMPED,
    TRANSFORM_STAMPED,
)
from surgcalib.data.yaml_io import load_yaml
from surgcalib.errors import ConfigError, DataError

CP_FRAMES = ("reported", "local")
_ARM_JS = re.compile(r"^(?P<ns>(?:/[^/]+)*)/(?P<arm>PSM\d+)/measured_js$")
_IMAGE = re.compile(r"^(?P<ns>(?:/[^/]+)*)/(?P<side>left|right)/(?P<kind>image_raw|image_rect_color|image_rect)"
                    r"(?P<compressed>/compressed)?$")
_IMAGE_PREFERENCE = ("image_raw", "image_rect_color", "image_rect")
#: The message types each role accepts.
ROLE_TYPES = {"measured_js": (JOINT_STATE,), "jaw": (JOINT_STATE,),
              "measured_cp": (POSE_STAMPED, TRANSFORM_STAMPED), "image": (IMAGE, COMPRESSED_IMAGE),
              "camera_info": (CAMERA_INFO,)}
_ARM_KEYS = ("measured_js", "jaw", "measured_cp")
_CAMERA_KEYS = ("image", "camera_info")


@dataclass(frozen=True)
class ArmTopics:
    """One arm's topics (``jaw`` None when the bag has none)."""

    measured_js: str
    jaw: str | None
    measured_cp: str


@dataclass(frozen=True)
class CameraTopics:
    """One camera side's image and camera-info topics (``image`` None: that side's camera_info only);
    ``rectified`` when the images are (the right side without images: as the left)."""

    image: str | None
    camera_info: str
    rectified: bool


@dataclass(frozen=True)
class TopicMap:
    """The topics an import reads: per arm, per camera side (``right`` None without any right topic)."""

    arms: dict[str, ArmTopics]
    left: CameraTopics
    right: CameraTopics | None

    def pairs(self) -> list[tuple[str, str]]:
        """``(topic, role)`` of every topic used (role a key of :data:`ROLE_TYPES`)."""
        out = []
        for arm in self.arms.values():
            out += [(arm.measured_js, "measured_js"), (arm.measured_cp, "measured_cp")]
            if arm.jaw is not None:
                out.append((arm.jaw, "jaw"))
        for _, cam in self.cameras():
            out += ([] if cam.image is None else [(cam.image, "image")]) + [(cam.camera_info, "camera_info")]
        return out

    def cameras(self) -> list[tuple[str, CameraTopics]]:
        """``(side, topics)`` of each camera side the import reads (``right`` left out when None)."""
        return [(s, c) for s, c in (("left", self.left), ("right", self.right)) if c is not None]

    def roles(self) -> dict[str, str]:
        """``{topic: role}`` (:meth:`pairs`; :func:`find_topics` makes sure no topic has two roles)."""
        return dict(self.pairs())

    def to_dict(self) -> dict:
        """JSON-ready description (``import.json``)."""
        cams = {s: (None if c is None else vars(c)) for s, c in (("left", self.left), ("right", self.right))}
        return {"arms": {a: vars(t) for a, t in self.arms.items()}, **cams}


def read_topics_file(path: Path) -> dict:
    """The ``--topics`` file (module docstring), its keys checked (:class:`ConfigError` naming the file)."""
    try:
        data = load_yaml(path)
    except DataError as exc:
        raise ConfigError(str(exc)) from None
    if not isinstance(data, dict) or set(data) - {"arms", "left", "right"}:
        raise ConfigError(f"{path}: expected a mapping with keys arms, left, right (got {data!r})")
    for arm, entry in (data.get("arms") or {}).items():
        _check_keys(entry, _ARM_KEYS, path, f"arms.{arm}")
    for side in ("left", "right"):
        if side in data:
            _check_keys(data[side], _CAMERA_KEYS, path, side)
    return data


def _check_keys(entry: Any, keys: tuple[str, ...], path: Path, where: str) -> None:
    if not isinstance(entry, dict) or set(entry) - set(keys):
        raise ConfigError(f"{path}: {where}: expected a mapping with keys among {', '.join(keys)}, got {entry!r}")


def find_topics(types: Mapping[str, str], bag: Path, arms: list[str] | None = None, cp: str = "reported",
                overrides: dict | None = None) -> TopicMap:
    """The :class:`TopicMap` of a bag whose topics and message types are ``types``.

    Raises:
        DataError: a required topic is missing, ambiguous, or of another message type (names the bag).
    """
    if cp not in CP_FRAMES:
        raise ConfigError(f"--cp must be one of {', '.join(CP_FRAMES)}, got {cp!r}")
    overrides = overrides or {}
    arm_overrides = overrides.get("arms") or {}
    found = _find_arms(types)
    unknown = [a for a in (arms if arms is not None else arm_overrides) if a not in ARMS]
    if unknown:
        raise ConfigError(f"--arms / --topics: {', '.join(unknown)} not an instrument arm surgcalib imports "
                          f"(expected some of {', '.join(ARMS)})")
    names = list(arms) if arms is not None else sorted({a for a in found if a in ARMS} | set(arm_overrides))
    if not names:
        raise DataError(f"{bag}: no arm found: no topic .../PSM<n>/measured_js (topics: {_listing(types)}); "
                        f"name them with --topics")
    table = {arm: _arm_topics(arm, found.get(arm), arm_overrides.get(arm) or {}, types, bag, cp) for arm in names}
    left = _camera(types, bag, "left", overrides.get("left") or {}, None)
    right = _camera(types, bag, "right", overrides.get("right") or {}, _namespace(left.image))
    if right is not None and right.image is None:
        right = CameraTopics(None, right.camera_info, left.rectified)
    if right is not None and right.rectified != left.rectified:
        kinds = ("raw", "rectified")
        raise DataError(f"{bag}: the left images are {kinds[left.rectified]} but the right ones "
                        f"{kinds[right.rectified]} ({left.image}, {right.image}); name both with --topics")
    topic_map = TopicMap(table, left, right)
    pairs = topic_map.pairs()
    for topic, role in pairs:
        _check_type(types, bag, topic, role)
    if len(pairs) != len(topic_map.roles()):
        raise DataError(f"{bag}: a topic is used for two things ({pairs}); name each with --topics")
    return topic_map


def _find_arms(types: Mapping[str, str]) -> dict[str, list[str]]:
    """``{arm: [namespaces]}`` of the ``measured_js`` topics (set-up joints excluded)."""
    found: dict[str, list[str]] = {}
    for topic in types:
        m = _ARM_JS.match(topic)
        if m and "SUJ" not in m["ns"].split("/"):
            found.setdefault(m["arm"], []).append(m["ns"])
    return found


def _arm_topics(arm: str, spaces: list[str] | None, given: dict, types: Mapping[str, str], bag: Path,
                cp: str) -> ArmTopics:
    if spaces is not None and len(spaces) > 1 and not {"measured_js", "measured_cp"} <= set(given):
        raise DataError(f"{bag}: {arm} appears in several namespaces {sorted(spaces)}; choose one with --topics")
    base = f"{spaces[0]}/{arm}" if spaces else None
    cp_name = "measured_cp" if cp == "reported" else "local/measured_cp"
    js = given.get("measured_js") or (f"{base}/measured_js" if base else None)
    cp_topic = given.get("measured_cp") or (f"{base}/{cp_name}" if base else None)
    jaw = given.get("jaw") or (f"{base}/jaw/measured_js" if base and f"{base}/jaw/measured_js" in types
                               and not _switched_off(given, "jaw") else None)
    for role, topic in (("measured_js", js), ("measured_cp", cp_topic)):
        if topic is None or topic not in types:
            want = topic or f".../{arm}/{cp_name if role == 'measured_cp' else role}"
            raise DataError(f"{bag}: topic {want} ({arm} {role}) not in the bag (topics: {_listing(types)})")
    if jaw is not None and jaw not in types:
        raise DataError(f"{bag}: topic {jaw} ({arm} jaw) not in the bag (topics: {_listing(types)})")
    return ArmTopics(js, jaw, cp_topic)


def _switched_off(given: dict, key: str) -> bool:
    """Whether the topics file gives ``key`` as ``null``: that topic is not read."""
    return key in given and given[key] is None


def _camera(types: Mapping[str, str], bag: Path, side: str, given: dict, ns_hint: str | None) -> CameraTopics | None:
    """One side's topics. The right side is optional: without right images its camera_info alone (found in
    the left images' namespace ``ns_hint``), None without either."""
    image = None if _switched_off(given, "image") else given.get("image") or _find_image(types, bag, side, ns_hint)
    if image is None and side == "left":
        raise DataError(f"{bag}: no left image topic (.../left/image_raw[/compressed], .../left/image_rect_color, "
                        f".../left/image_rect; topics: {_listing(types)}); name it with --topics")
    if image is not None and image not in types:
        raise DataError(f"{bag}: topic {image} ({side} image) not in the bag (topics: {_listing(types)})")
    ns = _namespace(image) if image is not None else ns_hint
    info = given.get("camera_info") or (None if ns is None else f"{ns}/{side}/camera_info")
    if info is None or info not in types:
        if image is None:
            return None
        raise DataError(f"{bag}: topic {info} ({side} camera_info) not in the bag: the camera's calibration is "
                        f"needed for StereoCalibrationDVRK.ini; name it with --topics")
    m = None if image is None else _IMAGE.match(image)
    return CameraTopics(image, info, rectified=bool(m) and m["kind"] != "image_raw")


def _find_image(types: Mapping[str, str], bag: Path, side: str, ns_hint: str | None) -> str | None:
    candidates = [(m["ns"], _IMAGE_PREFERENCE.index(m["kind"]), bool(m["compressed"]), t)
                  for t in types if (m := _IMAGE.match(t)) and m["side"] == side]
    if ns_hint is not None:
        candidates = [c for c in candidates if c[0] == ns_hint] or candidates
    spaces = sorted({c[0] for c in candidates})
    if len(spaces) > 1:
        raise DataError(f"{bag}: {side} images in several namespaces {spaces}; choose one with --topics")
    return min(candidates)[3] if candidates else None


def _namespace(image_topic: str) -> str:
    """The namespace before ``/<side>/...`` of an image topic (its parent's parent when not a dVRK name)."""
    m = _IMAGE.match(image_topic)
    return m["ns"] if m else image_topic.rsplit("/", 2)[0]


def _check_type(types: Mapping[str, str], bag: Path, topic: str, role: str) -> None:
    if types[topic] not in ROLE_TYPES[role]:
        raise DataError(f"{bag}: topic {topic} has message type {types[topic]}, which a {role} topic cannot have "
                        f"(expected {' or '.join(ROLE_TYPES[role])})")


def _listing(types: Mapping[str, str]) -> str:
    names = sorted(types)
    return ", ".join(names[:30]) + (f", ... ({len(names)} in all)" if len(names) > 30 else "") if names else "none"
