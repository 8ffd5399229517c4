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
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from surgcalib.arms import ARM_NUMBERS
from surgcalib.arms import ARMS as ALL_ARMS
from surgcalib.data.synth.camera import StereoRig, ini_rig, surgpose_rig
from surgcalib.data.synth.errors import LEVELS, ErrorModel, sample_error_model
from surgcalib.data.synth.files import write_files
from surgcalib.data.synth.lnd import keypoint_shift
from surgcalib.data.synth.motion import (
    FPS,
    SHAFT_OFFSET,
    ArmSetup,
    forward,
    setup_arm,
    trajectory,
)
from surgcalib.data.synth.scene import Scene
from surgcalib.data.synth.session import Session, VideoTruth
from surgcalib.data.synth.tissue import make_tissue
from surgcalib.data.synth.views import SIDES, Found, Views, video_writers
from surgcalib.data.synth.world import (
    World,
    apply_camera,
    apply_kinematics,
    apply_tissue,
    imperfections,
    materials,
    sample_world,
)
from surgcalib.errors import SurgcalibError
from surgcalib.kinematics import PSM

#: SurgPose's arms: the twin's default, drawn from every session's stream.
ARMS = ("PSM1", "PSM3")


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


def _check_arms(arms: Sequence[str]) -> None:
    """A twin holds one or more arms of :data:`surgcalib.arms.ARMS`; PSM2 and PSM3 would share the
    left-hand place (:mod:`.motion`), so they do not go together."""
    bad = [a for a in arms if a not in ALL_ARMS]
    if bad or not arms or len(set(arms)) != len(arms):
        raise SurgcalibError(f"arms must be distinct arms of {', '.join(ALL_ARMS)}, got {list(arms)}")
    if "PSM2" in arms and "PSM3" in arms:
        raise SurgcalibError("arms: PSM2 and PSM3 are both placed as the left-hand instrument; give one of them")


def _draw_arms(seed: int, rng: np.random.Generator, arms: Sequence[str], psm: PSM, rig: StereoRig, depth: float,
               noise: str, world: World) -> tuple[dict[str, ArmSetup], dict[str, ErrorModel], dict[str, np.ndarray]]:
    """Placement, error model and dot offsets of each arm. SurgPose's two arms are drawn from the session
    stream ``rng`` whether asked for or not (a seed's PSM1 is the same with or without PSM3); any other
    arm from its own stream, after them."""
    setups = {a: setup_arm(a, psm, rig, rng, depth) for a in ARMS}
    errs = {a: apply_kinematics(sample_error_model(noise, rng), world.kinematics) for a in ARMS}
    offsets = {a: _dot_offsets(rng) for a in ARMS}
    for a in arms:
        if a not in ARMS:
            own = np.random.default_rng(np.random.SeedSequence([seed, 0, ARM_NUMBERS[a]]))
            setups[a] = setup_arm(a, psm, rig, own, depth)
            errs[a] = apply_kinematics(sample_error_model(noise, own), world.kinematics)
            offsets[a] = _dot_offsets(own)
    return setups, errs, offsets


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
    _check_arms(arms)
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
    setups, errs, offsets = _draw_arms(seed, rng, arms, psm, rig, depth, noise, world)
    if dots == "exact":
        offsets = {a: np.zeros((7, 3)) for a in offsets}
    scene = Scene(rig, tissue, paint_dots=markers == "visible", materials=materials(world.appearance),
                  falloff=world.appearance.falloff)
    return Session(seed=seed, noise=noise, size=(W, H), fps=float(fps), rig=rig, scene=scene,
                   arms={a: setups[a] for a in arms}, errors={a: errs[a] for a in arms}, psm=psm,
                   dots=dots, markers=markers, dot_offsets={a: offsets[a] for a in arms},
                   imperfections=imperfections(world.appearance), labels=world.labels, world=world)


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
    try:
        _build_video(session, tmp, video, frames, lag, pbar, threads, images)
    except BaseException:  # nothing half-written stays beside the finished videos
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def _build_video(session: Session, tmp: Path, video: int, frames: int, lag: int, pbar: tqdm | None, threads: int,
                 images: bool) -> None:
    """Every file of one video into the folder ``tmp`` (see :func:`write_video`)."""
    (tmp / "regular").mkdir(parents=True)
    if images:
        for side in SIDES:
            (tmp / f"masks_{side}").mkdir()
    views = Views.of(session, video, frames, simulate_video(session, video, frames, lag), images)
    writers = video_writers(tmp, session)
    found = Found.empty(list(session.arms), frames)
    pool = ThreadPoolExecutor(max_workers=threads) if threads > 1 else None
    try:
        for n in range(frames):
            if pool is None:
                results = [views.render(n, 0), views.render(n, 1)]
            else:
                results = [f.result() for f in [pool.submit(views.render, n, si) for si in (0, 1)]]
            for si, (side, (img, mask, vis, lab, order)) in enumerate(zip(SIDES, results)):
                if images:
                    writers[side].write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                    cv2.imwrite(str(tmp / f"masks_{side}" / f"frame{n}.png"), mask)
                else:
                    writers[side].write(views.grey)
                found.add(session, n, si, mask, vis, lab, order)
            if pbar is not None:
                pbar.update(1)
    finally:
        if pool is not None:
            pool.shutdown()
        for w in writers.values():
            w.release()
    write_files(tmp, session, video, frames, lag, views.truth, found.labels(images))


def write_twin(out: str | Path, videos: Iterable[int] = (0,), frames: int = 1000, size: tuple[int, int] = (640, 512),
               arms: Sequence[str] = ARMS, seed: int = 0, noise: str = "realistic", lag: int | None = None,
               dots: str = "exact", progress: bool = True, threads: int | None = None,
               fps: float = FPS, images: bool | Iterable[int] = True, markers: str = "uv",
               vary: str = "none", vary_axes: str | Sequence[str] = "all", world: World | None = None) -> list[Path]:
    """Write twin recordings ``OUT/<video:06d>/`` (module docstring) and return their folders.

    Args:
        out: root folder (created once the session is drawn; removed again when no video was written).
        videos: video indices (each its own trajectories; the session is shared).
        frames: frames per video (>= 2).
        size: ``(W, H)`` of the images.
        arms: arms to write: PSM1 (the right-hand instrument) and PSM3 or PSM2 (the left-hand one).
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
    world, lag = _check_twin_args(videos, frames, seed, lag, vary, vary_axes, world)
    session = make_session(seed, tuple(size), tuple(arms), noise, dots, fps, markers, world)
    threads = min(2, os.cpu_count() or 1) if threads is None else threads
    return _write_videos(session, Path(out), videos, frames, lag, progress, threads, images)


def _check_twin_args(videos: list[int], frames: int, seed: int, lag: int | None, vary: str,
                     vary_axes: str | Sequence[str], world: World | None) -> tuple[World, int]:
    """Check :func:`write_twin`'s counts and return its world (given or drawn from ``seed``) and lag."""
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
    return world, lag


def _write_videos(session: Session, out: Path, videos: list[int], frames: int, lag: int, progress: bool,
                  threads: int, images: bool | Iterable[int]) -> list[Path]:
    """Write each video of ``session`` under ``out`` (created here; removed again if none was written)."""
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    rendered = None if isinstance(images, bool) else set(images)
    paths = []
    try:
        with tqdm(total=frames * len(videos), desc="synth", unit="frame", disable=not progress) as pbar:
            for v in videos:
                pbar.set_postfix_str(f"video {v:06d}")
                render = images if rendered is None else v in rendered
                paths.append(write_video(session, out, v, frames, lag, pbar, threads, images=render))
    except BaseException:
        if created and not any(out.iterdir()):
            out.rmdir()
        raise
    return paths
