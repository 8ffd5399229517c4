"""What an importer has read, before pairing: image stamps, kinematics streams, the camera, frames on demand.

Both importers (ROS bags, video + CSV) fill an :class:`ImportSource`; :mod:`.assemble` pairs it and
writes the SurgPose folder. Roles of an arm's streams: ``measured_js`` (``[M, 6]`` q1..q6),
``jaw`` (``[M, 1]``, optional) and ``measured_cp`` (``[M, 4, 4]``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from surgcalib.data.importers.sync import Stream
from surgcalib.data.stereo import StereoCamera

#: ``frames(side, indices)`` yields ``(index, rgb uint8 [H, W, 3])`` for each wanted source index of that
#: camera, in the source's own order (each index once).
FrameReader = Callable[[str, Iterable[int]], Iterator[tuple[int, np.ndarray]]]
ARM_ROLES = ("measured_js", "jaw", "measured_cp")


@dataclass
class ImportSource:
    """One recording as read.

    Attributes:
        name: the bag or video (every message names it).
        kind: ``"ros1 bag"``, ``"ros2 bag"`` or ``"video + csv"``.
        stamps: side -> ``[F]`` int ns stamps of the images in source order (``right`` may be absent).
        streams: arm -> role -> :class:`Stream` (roles :data:`ARM_ROLES`; ``jaw`` may be absent).
        camera: the stereo pair at the images' size.
        frames: the frame reader (:data:`FrameReader`).
        described: what ``import.json`` says about where each thing came from (topics, columns, camera).
    """

    name: str
    kind: str
    stamps: dict[str, np.ndarray]
    streams: dict[str, dict[str, Stream]]
    camera: StereoCamera
    frames: FrameReader
    described: dict = field(default_factory=dict)
