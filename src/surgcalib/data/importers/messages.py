"""ROS messages (as ``rosbags`` deserialises them, ROS 1 or ROS 2) to numpy: stamps, joints, poses, images.

Field names differ between ROS versions (``K``/``k``, ``D``/``d``, ...; ``seq`` only in ROS 1): every
reader here accepts both. Message types are named as ``rosbags`` names them (``sensor_msgs/msg/Image``
for ROS 1 bags as well).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from surgcalib.data.surgpose import ROTATION_TOLERANCE
from surgcalib.errors import DataError
from surgcalib.geometry.se3 import make_T

JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
#: Distortion models whose coefficients are OpenCV's (k1, k2, p1, p2, k3[, k4, k5, k6]).
OPENCV_MODELS = ("plumb_bob", "rational_polynomial", "")
#: The dVRK's names of a PSM's six joints, in the order of q1..q6 (``/PSM1/measured_js``).
PSM_JOINT_NAMES = ("outer_yaw", "outer_pitch", "outer_insertion", "outer_roll", "outer_wrist_pitch",
                   "outer_wrist_yaw")

_BAYER = {"bayer_rggb8": cv2.COLOR_BayerBG2RGB, "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
          "bayer_gbrg8": cv2.COLOR_BayerGR2RGB, "bayer_grbg8": cv2.COLOR_BayerGB2RGB}
_COLOUR = {"rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB),
           "bgra8": (4, cv2.COLOR_BGRA2RGB), "mono8": (1, cv2.COLOR_GRAY2RGB), "8uc1": (1, cv2.COLOR_GRAY2RGB),
           "8uc3": (3, cv2.COLOR_BGR2RGB)}


def _field(msg: Any, name: str) -> Any:
    """``msg.<name>`` under its ROS 2 (lower-case) or ROS 1 (upper-case) spelling."""
    for spelling in (name.lower(), name.upper()):
        if hasattr(msg, spelling):
            return getattr(msg, spelling)
    raise AttributeError(name)


def stamp_ns(msg: Any) -> int:
    """The header stamp of ``msg`` in nanoseconds."""
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def joint_positions(msg: Any, count: int, where: str) -> np.ndarray:
    """``[count]`` positions of a JointState, in the dVRK's order (:data:`PSM_JOINT_NAMES`) when the message
    names exactly those joints in another order; another number of values is a :class:`DataError`."""
    q = np.asarray(msg.position, dtype=np.float64).reshape(-1)
    names = [str(n) for n in getattr(msg, "name", [])]
    if q.size != count:
        raise DataError(f"{where}: a JointState with {q.size} positions {names}, expected {count}")
    if count == len(PSM_JOINT_NAMES) and len(names) == count and set(names) == set(PSM_JOINT_NAMES):
        q = q[[names.index(n) for n in PSM_JOINT_NAMES]]
    return q


def pose_matrix(msg: Any, where: str) -> np.ndarray | None:
    """``[4, 4]`` pose of a PoseStamped or TransformStamped (metres; quaternion x, y, z, w); None when it
    holds NaN (a sample the publisher did not have). A zero quaternion is a :class:`DataError`."""
    if hasattr(msg, "pose"):
        p, q = msg.pose.position, msg.pose.orientation
    else:
        p, q = msg.transform.translation, msg.transform.rotation
    quat, t = np.array([q.x, q.y, q.z, q.w], np.float64), np.array([p.x, p.y, p.z], np.float64)
    if not (np.isfinite(quat).all() and np.isfinite(t).all()):
        return None
    if np.linalg.norm(quat) < 1e-6:
        raise DataError(f"{where}: a pose with a zero quaternion (x, y, z, w = {quat.tolist()}): not a rotation")
    return make_T(Rotation.from_quat(quat).as_matrix(), t)


def decode_image(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """An Image or CompressedImage as ``uint8 [H, W, 3]`` RGB. A compressed image whose ``format`` names a
    Bayer encoding (``"bayer_rggb8; png compressed"``, as ``compressed_image_transport`` writes it) is the
    mosaic, demosaiced like the raw one."""
    if msgtype == COMPRESSED_IMAGE:
        data = np.frombuffer(bytes(msg.data), np.uint8)
        fmt = str(getattr(msg, "format", "")).lower()
        bayer = next((code for name, code in _BAYER.items() if name in fmt), None)
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED if bayer is not None else cv2.IMREAD_COLOR) if data.size else None
        if img is None:
            raise DataError(f"{where}: cannot decode a compressed image (format {msg.format!r}, {data.size} bytes)")
        if bayer is not None:
            if img.ndim != 2 or img.dtype != np.uint8:
                raise DataError(f"{where}: a compressed {fmt.split(';')[0]} image that is not one 8-bit channel "
                                f"(decoded as {img.shape} {img.dtype})")
            return cv2.cvtColor(img, bayer)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    encoding = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    rows = np.frombuffer(bytes(msg.data), np.uint8)
    if rows.size < h * step:
        raise DataError(f"{where}: image data has {rows.size} bytes, expected {h} rows of {step}")
    rows = rows[:h * step].reshape(h, step)
    if encoding in _BAYER:
        return cv2.cvtColor(np.ascontiguousarray(rows[:, :w]), _BAYER[encoding])
    if encoding not in _COLOUR:
        raise DataError(f"{where}: image encoding {msg.encoding!r} is not supported "
                        f"(expected one of {', '.join(sorted(_COLOUR) + sorted(_BAYER))})")
    channels, code = _COLOUR[encoding]
    img = np.ascontiguousarray(rows[:, :w * channels].reshape(h, w, channels))
    return img if code is None else cv2.cvtColor(img, code)


@dataclass(frozen=True)
class CameraInfo:
    """One camera's ``sensor_msgs/CameraInfo``.

    Attributes:
        size: ``(width, height)`` of the raw images.
        K: ``[3, 3]`` intrinsics of the raw images; D: OpenCV distortion; R: ``[3, 3]`` rectification
            rotation (rectified from raw camera); P: ``[3, 4]`` rectified projection.
        model: the distortion model's name.
    """

    size: tuple[int, int]
    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    P: np.ndarray
    model: str


def camera_info(msg: Any, where: str) -> CameraInfo:
    """A CameraInfo message; a distortion model other than OpenCV's is a :class:`DataError`."""
    model = str(msg.distortion_model)
    if model not in OPENCV_MODELS:
        raise DataError(f"{where}: distortion model {model!r} is not supported (expected plumb_bob or "
                        f"rational_polynomial)")
    return camera_info_arrays((int(msg.width), int(msg.height)), _field(msg, "K"), _field(msg, "D"),
                              _field(msg, "R"), _field(msg, "P"), model, where)


def camera_info_arrays(size: tuple[int, int], K: Any, D: Any, R: Any, P: Any, model: str, where: str) -> CameraInfo:
    """A :class:`CameraInfo` from its values, checked (finite, the right counts, R a rotation)."""
    try:
        K, D = np.asarray(K, float).reshape(3, 3), np.asarray(D, float).reshape(-1)
        R, P = np.asarray(R, float).reshape(3, 3), np.asarray(P, float).reshape(3, 4)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}: camera info K (9), D, R (9), P (12) values expected: {exc}") from None
    if not all(np.all(np.isfinite(a)) for a in (K, D, R, P)):
        raise DataError(f"{where}: camera info holds NaN or inf")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or min(size) <= 0:
        raise DataError(f"{where}: camera info has no calibration (K = {K.tolist()}, size {size})")
    if D.size > 8:
        raise DataError(f"{where}: {D.size} distortion coefficients, expected at most 8 (OpenCV order)")
    if np.abs(R @ R.T - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(R) < 0:
        raise DataError(f"{where}: camera info R is not a rotation (RRᵀ differs from I by more than "
                        f"{ROTATION_TOLERANCE:g})")
    U, _, Vt = np.linalg.svd(R)   # the nearest rotation: calibration files round R to a few decimals
    return CameraInfo(size, K, np.concatenate([D, np.zeros(8 - D.size)]), U @ Vt, P, model)
