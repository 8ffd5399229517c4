"""Pairing a trajectory's image frames with its kinematics samples: lengths, lag, per-arm arrays.

Frame counts: image frames ``n < n_frames = min(left frames, right frames, kinematics samples)``. Streams
are paired by index from the start; when their lengths differ by up to ``MAX_LENGTH_GAP`` (2) entries
(SurgPose's 1000 frames vs 1001 samples; a recorder that stopped one stream a frame early) the longer
streams' trailing entries are dropped and reported; a larger difference is an error (a truncated video
or files of different recordings). The same rule pairs the two kinematics files and the gripper angles
(:mod:`surgcalib.data.surgpose`). Lag ``L`` of an arm: image frame ``n`` is paired with kinematics sample
``n + L``; frames whose sample falls outside the recording are marked invalid (NaN in the arrays).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from surgcalib.data.lag_file import LAG_FILE_NAME, read_lag_file
from surgcalib.data.report import ArmReport
from surgcalib.data.surgpose import ARM_KEYPOINT_IDS, MAX_LENGTH_GAP, TIP_IDS, sample_gaps, span_text
from surgcalib.data.video import FrameSource
from surgcalib.errors import DataError

LagSpec = None | int | Mapping[str, int] | str | os.PathLike


def resolve_lag(lag: LagSpec, folder: Path, arms: Iterable[str]) -> tuple[dict[str, int], str]:
    """Lag per arm and where it came from (``"argument"``, a lag file's path or ``"none (0)"``)."""
    arms = list(arms)
    if lag is None:
        path = folder / LAG_FILE_NAME
        if not path.is_file():
            return {a: 0 for a in arms}, "none (0)"
        lag, source = read_lag_file(path), str(path)
    elif isinstance(lag, (str, os.PathLike)):
        source = str(lag)
        lag = read_lag_file(Path(lag))
    else:
        source = "argument"
    if isinstance(lag, bool):
        raise DataError(f"lag must be an int or {{arm: int}}, got {lag!r}")
    if isinstance(lag, (int, np.integer)):
        return {a: int(lag) for a in arms}, source
    out = {}
    for a in arms:
        value = lag.get(a, 0)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise DataError(f"{source}: lag of {a} is {value!r}, expected an integer number of frames")
        out[a] = int(value)
    return out, source


def count_frames(left: FrameSource, right: FrameSource | None, n_kin: int, folder: Path,
                 dropped: list[str]) -> int:
    """``n_frames`` of the recording (the shortest of the videos and the kinematics); what was cut from
    the longer streams is appended to ``dropped``."""
    n_img = left.n_frames
    if right is not None and right.n_frames != left.n_frames:
        if abs(right.n_frames - left.n_frames) > MAX_LENGTH_GAP:
            raise DataError(f"{right.path}: {right.n_frames} frames but {left.path} has {left.n_frames} "
                            f"(mismatched lengths: expected at most {MAX_LENGTH_GAP} frames of difference)")
        n_img = min(n_img, right.n_frames)
        longer = left if left.n_frames > n_img else right
        dropped.append(f"{span_text(n_img, longer.n_frames, 'frame')} of {longer.path} (left {left.n_frames}, right "
                       f"{right.n_frames} frames)")
    image_path = str(left.path)
    if n_img < n_kin - MAX_LENGTH_GAP:
        raise DataError(f"{image_path}: {n_img} frames but {n_kin} kinematics samples in {folder}: truncated video "
                        f"(expected {n_kin}, within {MAX_LENGTH_GAP} frames)")
    if n_img > n_kin + MAX_LENGTH_GAP:
        raise DataError(f"{folder}: api_cp_data.yaml / api_jp_data.yaml hold {n_kin} samples but {image_path} has "
                        f"{n_img} frames (mismatched lengths: expected at most {MAX_LENGTH_GAP} frames of difference)")
    if n_img > n_kin:
        dropped.append(f"{span_text(n_kin, n_img, 'image frame')} ({image_path} has {n_img} frames, the kinematics "
                       f"{n_kin} samples)")
    elif n_img < n_kin:
        dropped.append(f"{span_text(n_img, n_kin, 'kinematics sample')}: no image frame ({image_path} has {n_img} "
                       f"frames, the kinematics {n_kin} samples)")
    return min(n_img, n_kin)


@dataclass(frozen=True)
class PairedArm:
    """One arm's kinematics at the image frames (``[N, ...]``, NaN where ``valid`` is False)."""

    joints: np.ndarray
    cp: np.ndarray
    jaw: np.ndarray | None
    valid: np.ndarray
    samples: np.ndarray  # [N] kinematics sample n + lag of each frame (out of range where not valid)


def pair_arm(cp: np.ndarray, jp: np.ndarray, jaw: np.ndarray | None, lag: int, n_frames: int) -> PairedArm:
    """Image frame ``n`` <- kinematics sample ``n + lag`` of one arm's ``[M, ...]`` arrays (a sample with NaN
    in ``cp`` or ``jp``, a gap of the recording, pairs no frame)."""
    n_kin = len(cp)
    k = np.arange(n_frames) + lag
    kk = np.clip(k, 0, n_kin - 1)
    ok = (k >= 0) & (k < n_kin) & ~sample_gaps(cp, jp)[kk]
    return PairedArm(joints=np.where(ok[:, None], jp[kk], np.nan), cp=np.where(ok[:, None, None], cp[kk], np.nan),
                     jaw=None if jaw is None else np.where(ok, jaw[kk], np.nan), valid=ok, samples=k)


def arm_report(arm: str, paired: PairedArm, lag: int, n_kin: int, kp_left: np.ndarray, kp_right: np.ndarray,
               jaw_source: str) -> ArmReport:
    """What the pairing and the labels of ``arm`` amount to (``kp_*``: ``[N, N_KEYPOINT_IDS, 2]``)."""
    ids = np.asarray(ARM_KEYPOINT_IDS[arm]) - 1
    tips = np.asarray(TIP_IDS[arm]) - 1
    ok = paired.valid

    def no_labels(kp: np.ndarray) -> int:
        return int((~np.isfinite(kp[:, ids, 0]).any(axis=1)).sum())

    def both_tips(kp: np.ndarray) -> int:
        return int(np.isfinite(kp[:, tips, 0]).all(axis=1).sum())

    return ArmReport(lag=lag, n_valid=int(ok.sum()), n_unpaired=int((~ok).sum()),
                     n_unused_samples=int(n_kin - np.unique(paired.samples[ok]).size),
                     n_no_labels_left=no_labels(kp_left), n_no_labels_right=no_labels(kp_right),
                     n_tips_left=both_tips(kp_left), n_tips_right=both_tips(kp_right), jaw_source=jaw_source)
