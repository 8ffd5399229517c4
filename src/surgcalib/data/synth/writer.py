"""``write_twin``: the digital twin's recordings on disk, in the SurgPose layout, with ground truth.

One call writes one *session* (one seed: the same camera, tissue, arm placements, hand-eye transforms and
error parameters for every video, as on a real dVRK set-up) as ``OUT/<video:06d>/`` folders:

``keypoints_{left,right}.yaml``, ``bbox_{left,right}.json``, ``api_cp_data.yaml``, ``api_jp_data.yaml``,
``gripper_angle.yaml`` (N-1 values), ``StereoCalibrationDVRK.ini``, ``regular/{left,right}_video.mp4``
(the layout of ``../shared/docs/surgpose-format.md``), plus ``masks_{left,right}/frame{N}.png`` (0 =
background, the arm's number elsewhere) and ``ground_truth.json``.

Lag ``L`` (``docs/architecture.md``): image frame ``n`` pairs with kinematics sample ``n + L``; the
kinematics files hold at index ``k`` the robot's state at image time ``k - L``.

A session lives in a *world* (:mod:`surgcalib.data.synth.world`, ``docs/twin.md``): the instrument's
dimensions, the labeller's conventions, the look, the camera, the motion, the kinematic errors, the
labels and the lag, drawn from the seed on their own random stream (``--vary``) or given (``--world``).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from surgcalib.data.synth.camera import StereoRig, ini_rig, surgpose_rig
from surgcalib.data.synth.errors import LEVELS, ErrorModel, sample_error_model
from surgcalib.data.synth.files import VideoLabels, write_files
from surgcalib.data.synth.labels import DOT_PAIRS, OCCLUSION_TOL, LabelStyle, bbox, dot_order, label_frame
from surgcalib.data.synth.lnd import keypoint_shift
from surgcalib.data.synth.motion import FPS, SHAFT_OFFSET, ArmSetup, forward, setup_arm, trajectory
from surgcalib.data.synth.scene import ArmState, Imperfections, Scene, finish, noise_bank
from surgcalib.data.synth.tissue import make_tissue
from surgcalib.data.synth.world import (ConventionsAxis, World, apply_camera, apply_kinematics, apply_tissue,
                                        imperfections, materials, sample_world)
from surgcalib.errors import SurgcalibError
from surgcalib.kinematics import PSM

ARMS = ("PSM1", "PSM3")


@dataclass
class Session:
    """What every video of one twin session shares.

    Attributes:
        seed, noise, size, fps: the arguments.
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


DOTS = ("exact", "jittered")
MARKERS = ("uv", "visible")
#: Frame of each keypoint (index 0..6) in the FK output: DH frame number or a jaw part.
_KP_FRAME = (4, 5, 6, "jaw_left", "jaw_right", 5, 4)


def _dot_offsets(rng: np.random.Generator) -> np.ndarray:
    """Painted-dot offsets ``[7, 3]`` (m, keypoint frames): a real instrument's dots are not where a
    model puts them. Shaft dots turn about the shaft (sigma 10 deg) and slide along it (0.5 mm); wrist dots
    slide on their face (0.4 mm); the pivot dot 0.15 mm; the tips are fixed by the geometry."""
    off = np.zeros((7, 3))
    for k, x in ((0, 0.004), (6, -0.004)):
        a = rng.normal(0.0, np.radians(10.0))
        off[k] = [x * np.cos(a) - x, x * np.sin(a), rng.normal(0.0, 0.0005)]
    for k in (1, 5):
        off[k] = [rng.normal(0.0, 0.0004), 0.0, rng.normal(0.0, 0.0004)]
    off[2] = [rng.normal(0.0, 0.00015), rng.normal(0.0, 0.00015), 0.0]
    return off


def make_session(seed: int = 0, size: tuple[int, int] = (640, 512), arms: Sequence[str] = ARMS,
                 noise: str = "realistic", dots: str = "exact", fps: float = FPS,
                 markers: str = "uv", world: World | None = None) -> Session:
    """Draw a session: camera, tissue, arm placements, error models, dot positions (all from ``seed``;
    ``markers`` draws nothing, so both settings of one seed show the same motion and labels) in
    ``world`` (default ``World()``; its kinematics level, when set, replaces ``noise``)."""
    world = World() if world is None else world
    noise = world.kinematics.level or noise
    if dots not in DOTS:
        raise SurgcalibError(f"dots must be one of {', '.join(DOTS)}, got {dots!r}")
    if markers not in MARKERS:
        raise SurgcalibError(f"markers must be one of {', '.join(MARKERS)}, got {markers!r}")
    if noise not in LEVELS:
        raise SurgcalibError(f"noise must be one of {', '.join(LEVELS)}, got {noise!r}")
    bad = [a for a in arms if a not in ARMS]
    if bad or not arms:
        raise SurgcalibError(f"arms must be a non-empty subset of {', '.join(ARMS)}, got {list(arms)}")
    if not 1.0 <= fps <= 120.0:
        raise SurgcalibError(f"fps must be within 1..120, got {fps}")
    W, H = size
    if W < 64 or H < 64:
        raise SurgcalibError(f"size must be at least 64x64, got {W}x{H}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0]))
    rig = ini_rig(apply_camera(surgpose_rig((W, H), rng), world.camera))
    tissue = make_tissue(rng, n=int(np.clip(2 ** np.ceil(np.log2(1.6 * W)), 512, 2048)))  # ~1 texel per pixel
    tissue = apply_tissue(tissue, world.appearance)
    psm = PSM.classic_lnd()
    depth = rng.uniform(0.10, 0.14)
    setups = {a: setup_arm(a, psm, rig, rng, depth) for a in ARMS}
    errs = {a: apply_kinematics(sample_error_model(noise, rng), world.kinematics) for a in ARMS}
    offsets = {a: _dot_offsets(rng) for a in ARMS}
    if dots == "exact":
        offsets = {a: np.zeros((7, 3)) for a in ARMS}
    scene = Scene(rig, tissue, paint_dots=markers == "visible", materials=materials(world.appearance),
                  falloff=world.appearance.falloff)
    return Session(seed=seed, noise=noise, size=(W, H), fps=float(fps), rig=rig, scene=scene,
                   arms={a: setups[a] for a in arms}, errors={a: errs[a] for a in arms}, psm=psm,
                   dots=dots, markers=markers, dot_offsets={a: offsets[a] for a in arms},
                   imperfections=imperfections(world.appearance), labels=world.labels, world=world)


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


def simulate_video(session: Session, video: int, frames: int, lag: int = 0) -> dict[str, VideoTruth]:
    """Trajectories, errors and forward kinematics of one video (see the module docstring for the lag).

    The keypoints are those of the world's instrument: on its surfaces, which differ from the kinematic
    model's table when the world's geometry does (``lnd.keypoint_shift``)."""
    rng = np.random.default_rng(np.random.SeedSequence([session.seed, 1, video]))
    motion = session.world.motion
    shift = keypoint_shift(session.world.geometry)
    t0, t1 = min(0, -lag), max(frames, frames - lag)
    t_all = np.arange(t0, t1)
    out = {}
    for name, arm in session.arms.items():
        q_all, jaw_all = trajectory(arm, session.psm, session.rig, session.scene.tissue, t_all, rng,
                                     session.fps, motion.amplitude, motion.articulation, motion.speed)
        qr_all, jr_all = session.errors[name].apply(q_all, jaw_all, rng)
        img = np.arange(frames) - t0
        kin = np.arange(frames) - lag - t0
        fk = forward(session.psm, q_all[img], jaw_all[img])
        T = arm.T_cam_rcm
        parts = np.einsum("ij,npjk->npik", T, fk["parts"])
        kp = fk["keypoints"]
        off = session.dot_offsets[name] + shift
        for k, fr in enumerate(_KP_FRAME):
            if np.any(off[k]):
                Rk = fk["frames"][:, fr, :3, :3] if isinstance(fr, int) else fk["parts"][:, 2 if fr == "jaw_left" else 3, :3, :3]
                kp[:, k] += Rk @ off[k]
        kp = kp @ T[:3, :3].T + T[:3, 3]
        fk_rep = forward(session.psm, qr_all[kin], jr_all[kin])
        out[name] = VideoTruth(q=q_all[img], jaw=jaw_all[img], keypoints=kp, parts=parts,
                               T_cam_tip=np.einsum("ij,njk->nik", T, fk["T_rcm_tip"]),
                               shaft_len=q_all[img, 2] + SHAFT_OFFSET + 0.02,
                               q_rep=qr_all[kin], jaw_rep=jr_all[kin],
                               cp=np.einsum("ij,njk->nik", arm.T_ref_rcm, fk_rep["T_rcm_tip"]))
    return out


def _image_motion(uv: np.ndarray, n: int, exposure: float = 0.5) -> np.ndarray:
    """Pixel motion ``[2]`` of a track ``uv [N, 2]`` during the exposure of frame ``n`` (``exposure`` in
    frame intervals)."""
    a, b = max(n - 1, 0), min(n + 1, len(uv) - 1)
    if b == a:
        return np.zeros(2)
    return exposure * (uv[b] - uv[a]) / (b - a)


def _label_order(session: Session, truth: dict[str, VideoTruth], video: int, n: int, si: int) -> dict[str, np.ndarray]:
    """Per arm, the keypoint each id is given on frame ``n`` of camera ``si`` (the world's conventions:
    the dots' azimuth or the one facing the camera; the labeller's swaps per video or per frame, each
    from its own stream)."""
    conv = session.world.conventions
    if conv == ConventionsAxis():
        return {a: np.arange(7) for a in session.arms}
    if conv.pair_swap == "none":
        draw = np.ones(len(ARMS))
    else:
        key = [session.seed, 7, 1, video] if conv.pair_swap == "video" else [session.seed, 7, 2, video, n, si]
        draw = np.random.default_rng(np.random.SeedSequence(key)).uniform(size=len(ARMS))
    origin = session.scene.grids[("left", "right")[si]].origin
    return {a: dot_order(truth[a].keypoints[n], origin, conv.dots == "facing", bool(draw[ARMS.index(a)] < conv.swap_rate))
            for a in session.arms}


def write_video(session: Session, out: Path, video: int, frames: int, lag: int = 0,
                pbar: tqdm | None = None, threads: int = 1, images: bool = True) -> Path:
    """Write one ``OUT/<video:06d>/`` folder (atomically: built beside it, then moved into place).

    ``threads`` > 1 renders the two cameras of a frame concurrently; the bytes do not depend on it.
    ``images=False`` writes an *evaluation-only* video: labels, kinematics, ini and ground truth
    exactly as with images (their random streams do not depend on the rendering), but no rendering:
    the two videos hold flat grey frames (the loader needs frames to count), and there are no
    ``masks_*/`` and ``bbox_*.json``. ``ground_truth.json`` says ``"images": false``.
    """
    name = f"{video:06d}"
    final = out / name
    tmp = out / f".{name}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "regular").mkdir(parents=True)
    if images:
        for side in ("left", "right"):
            (tmp / f"masks_{side}").mkdir()
    truth = simulate_video(session, video, frames, lag)
    rng = np.random.default_rng(np.random.SeedSequence([session.seed, 2, video]))
    rig, scene = session.rig, session.scene
    W, H = session.size
    arms = list(session.arms)
    # pixel tracks of every keypoint (true, distorted) for labels and motion blur
    tracks = {side: {a: rig.project(truth[a].keypoints.reshape(-1, 3), side).reshape(frames, 7, 2) for a in arms}
              for side in ("left", "right")}
    fourcc = cv2.VideoWriter_fourcc(*"mp4v")
    writers = {s: cv2.VideoWriter(str(tmp / "regular" / f"{s}_video.mp4"), fourcc, session.fps, (W, H)) for s in ("left", "right")}
    for s, w in writers.items():
        if not w.isOpened():
            raise SurgcalibError(f"{tmp / 'regular' / f'{s}_video.mp4'}: OpenCV cannot open an mp4v video writer")
    kp_files = {"left": {}, "right": {}}
    bbox_files = {"left": {}, "right": {}}
    swapped = {"left": [], "right": []}
    visible = {a: np.zeros((frames, 2, 7), bool) for a in arms}
    scale = W / 640.0
    exposure = 0.5 * session.fps / FPS  # a 1/60 s exposure, in frame intervals
    banks = [noise_bank((W, H), rng) for _ in range(2)] if images else None
    grey = np.full((H, W, 3), 128, np.uint8)
    dot_ids = {"left": [], "right": []}

    def render_view(n: int, si: int):
        """Image, mask, visibility and labels of frame ``n`` in camera ``si`` (own random streams for
        the image and for the labels, so the labels do not depend on whether images are made)."""
        side = ("left", "right")[si]
        states = [ArmState(label=session.arms[a].label, parts=truth[a].parts[n], keypoints=truth[a].keypoints[n],
                           shaft_length=float(truth[a].shaft_len[n]),
                           image_motion={side: _image_motion(tracks[side][a][:, 2], n, exposure)},
                           geometry=session.world.geometry) for a in arms]
        img = mask = None
        if images:
            r = np.random.default_rng(np.random.SeedSequence([session.seed, 3, video, n, si]))
            view = scene.render(states, side)
            img = finish(view, scene.grids[side], states, side, session.imperfections, r, scale, banks[si])
            mask = view.mask
        vis = {a: scene.visible(states, i, side, OCCLUSION_TOL) for i, a in enumerate(arms)}
        r_lab = np.random.default_rng(np.random.SeedSequence([session.seed, 4, video, n, si]))
        order = _label_order(session, truth, video, n, si)
        lab = label_frame({a: tracks[side][a][n][order[a]] for a in arms}, {a: vis[a][order[a]] for a in arms},
                          (W, H), n, session.labels, r_lab)
        return img, mask, vis, lab, order

    pool = ThreadPoolExecutor(max_workers=threads) if threads > 1 else None
    try:
        for n in range(frames):
            if pool is None:
                results = [render_view(n, 0), render_view(n, 1)]
            else:
                results = [f.result() for f in [pool.submit(render_view, n, si) for si in (0, 1)]]
            for si, (side, (img, mask, vis, lab, order)) in enumerate(zip(("left", "right"), results)):
                if images:
                    writers[side].write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                    cv2.imwrite(str(tmp / f"masks_{side}" / f"frame{n}.png"), mask)
                    bbox_files[side][str(n)] = {f"obj{i + 1}": bbox(mask, session.arms[a].label)
                                                for i, a in enumerate(arms)}
                else:
                    writers[side].write(grey)
                for a in arms:
                    visible[a][n, si] = vis[a]
                kp_files[side][n] = lab.points
                if lab.swapped:
                    swapped[side].append({"frame": n, "arms": lab.swapped})
                for a in arms:
                    pairs = [p for p, (i, _) in DOT_PAIRS.items() if order[a][i] != i]
                    if pairs:
                        dot_ids[side].append({"frame": n, "arm": a, "pairs": pairs})
            if pbar is not None:
                pbar.update(1)
    finally:
        if pool is not None:
            pool.shutdown()
        for w in writers.values():
            w.release()
    labels = VideoLabels(kp_files, bbox_files if images else None, visible, swapped, dot_ids)
    write_files(tmp, session, video, frames, lag, truth, labels)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def write_twin(out: str | Path, videos: Iterable[int] = (0,), frames: int = 1000, size: tuple[int, int] = (640, 512),
               arms: Sequence[str] = ARMS, seed: int = 0, noise: str = "realistic", lag: int | None = None,
               dots: str = "exact", progress: bool = True, threads: int | None = None,
               fps: float = FPS, images: bool | Iterable[int] = True, markers: str = "uv",
               vary: str = "none", vary_axes: str | Sequence[str] = "all", world: World | None = None) -> list[Path]:
    """Write twin recordings ``OUT/<video:06d>/`` (module docstring) and return their folders.

    Args:
        out: root folder (created).
        videos: video indices (each its own trajectories; the session is shared).
        frames: frames per video (>= 2).
        size: ``(W, H)`` of the images.
        arms: subset of ``("PSM1", "PSM3")``.
        seed: the same seed writes the same bytes (videos aside: encoders may differ).
        noise: kinematic error level, one of ``none``, ``realistic``, ``severe``.
        lag: image frame ``n`` pairs with kinematics sample ``n + lag``; None: the world's lag (0 unless
            the lag axis is varied; clipped to ``frames - 1`` frames).
        dots: "exact" paints the keypoint dots at the keypoint table of docs/conventions.md; "jittered"
            moves the shaft/wrist/pivot dots by a real instrument's sub-millimetre to millimetre amounts
            (the tips never move), so that a calibration cannot rely on the table being exact.
        markers: "uv" (default) labels the keypoints but leaves the instrument unmarked in the images, as
            SurgPose's white-light videos are (its markers are UV-reactive paint); "visible" paints coloured
            dots at the keypoints, which a detector trained on them learns to rely on.
        progress: show a tqdm bar.
        threads: render the two cameras in parallel when > 1; default ``min(2, cores)``. The output
            does not depend on it.
        fps: frame rate (SurgPose: 30). Motion is defined in seconds: at 6 fps, N frames show what every
            5th frame of a 5N-frame 30 fps video shows (longer trajectories for the same rendering cost).
        images: True (every video rendered), False (none), or the videos to render: the others are
            evaluation-only (:func:`write_video` with ``images=False``: same labels, kinematics and
            truth, grey frames, no masks), which is all the evaluation protocol reads from them.
        vary: variation level of the world (``world.VARY_LEVELS``): ``none`` is the twin's own world;
            the others draw a world from ``seed`` on its own random stream, so every other draw of the
            seed stays as it is.
        vary_axes: "all" or the axes to vary (``world.AXES``, a list or comma-separated).
        world: an explicit world instead of drawing one (``vary`` must then be "none").
            ``ground_truth.json`` holds the world under ``"world"`` unless it is ``World()``.
    """
    videos = list(videos)
    if frames < 2:
        raise SurgcalibError(f"frames must be >= 2, got {frames}")
    if not videos or min(videos) < 0:
        raise SurgcalibError(f"videos must be non-negative indices, got {videos}")
    if world is not None and vary != "none":
        raise SurgcalibError(f"give either a world or a variation level, not both (vary={vary!r})")
    if world is None:
        world = sample_world(vary, vary_axes, np.random.default_rng(np.random.SeedSequence([seed, 7])))
    if lag is None:  # the world's lag, within what the clip can hold
        lag = int(np.clip(world.lag.frames, 1 - frames, frames - 1))
    if abs(lag) >= frames:
        raise SurgcalibError(f"|lag| must be smaller than the number of frames ({frames}), got {lag}")
    if threads is None:
        threads = min(2, os.cpu_count() or 1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    session = make_session(seed, tuple(size), tuple(arms), noise, dots, fps, markers, world)
    paths = []
    with tqdm(total=frames * len(videos), desc="synth", unit="frame", disable=not progress) as pbar:
        for v in videos:
            pbar.set_postfix_str(f"video {v:06d}")
            render = images if isinstance(images, bool) else v in set(images)
            paths.append(write_video(session, out, v, frames, lag, pbar, threads, images=render))
    return paths
