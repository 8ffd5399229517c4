"""One twin session: what its videos share (:class:`Session`) and each video's motion (:class:`VideoTruth`).

:func:`~.writer.make_session` draws a session and :func:`~.writer.simulate_video` a video's truth;
:mod:`.views` renders and labels the frames from them and :mod:`.files` writes the text files.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from surgcalib.data.synth.camera import StereoRig
from surgcalib.data.synth.errors import ErrorModel
from surgcalib.data.synth.labels import LabelStyle
from surgcalib.data.synth.motion import ArmSetup
from surgcalib.data.synth.scene import Imperfections, Scene
from surgcalib.data.synth.world import World
from surgcalib.kinematics import PSM


@dataclass
class Session:
    """What every video of one twin session shares.

    Attributes:
        seed, noise, size, fps: the arguments of :func:`~.writer.make_session`.
        rig: the stereo camera (exactly as written to the ini).
        scene: the tissue, light and ray grids.
        arms: per arm its placement and true hand-eye transform.
        errors: per arm its kinematic error model.
        psm: the kinematic model (Classic PSM + LND 400006).
        dots: "exact" (dots at the keypoint table of docs/conventions.md) or "jittered".
        markers: "uv" (nothing marks the keypoints in the images: SurgPose's UV-reactive paint, which its
            white-light videos do not show) or "visible" (coloured dots are painted into the images).
        dot_offsets: per arm ``[7, 3]`` offset of each painted dot from its table position, in the
            keypoint's own frame (zero when exact; tips never move).
        world: the variation of instrument, look, camera, motion, errors and labeller
            (:mod:`surgcalib.data.synth.world`; ``World()`` is the twin's own world).
    """

    seed: int
    noise: str
    size: tuple[int, int]
    fps: float
    rig: StereoRig
    scene: Scene
    arms: dict[str, ArmSetup]
    errors: dict[str, ErrorModel]
    psm: PSM
    dots: str = "exact"
    markers: str = "uv"
    dot_offsets: dict[str, np.ndarray] = field(default_factory=dict)
    imperfections: Imperfections = field(default_factory=Imperfections)
    labels: LabelStyle = field(default_factory=LabelStyle)
    world: World = field(default_factory=World)


@dataclass
class VideoTruth:
    """One video's motion, true and reported (per arm arrays).

    Attributes:
        q, jaw: true joints ``[N, 6]`` / jaw ``[N]`` at image frames 0..N-1.
        keypoints: ``[N, 7, 3]`` true (painted-dot) keypoints in the left camera (m): what is labelled.
        parts: ``[N, 4, 4, 4]`` true part frames in the left camera.
        T_cam_tip: ``[N, 4, 4]`` true end-effector frame in the left camera.
        shaft_len: ``[N]`` visible shaft length (m).
        q_rep, jaw_rep: reported joints / jaw at kinematics samples 0..N-1.
        cp: ``[N, 4, 4]`` reported measured_cp at kinematics samples 0..N-1.
    """

    q: np.ndarray
    jaw: np.ndarray
    keypoints: np.ndarray
    parts: np.ndarray
    T_cam_tip: np.ndarray
    shaft_len: np.ndarray
    q_rep: np.ndarray
    jaw_rep: np.ndarray
    cp: np.ndarray
