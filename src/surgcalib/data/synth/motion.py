"""Where the twin's arms stand and how they move: RCM placement, hand-eye frames, smooth trajectories.

Per session (one seed), each arm gets an RCM 100-150 mm from the camera, outside the view on its side
(PSM1 is the right-hand instrument, PSM3 the left-hand one, as in SurgPose; PSM2 is placed as the
left-hand one too, as in the PSM1 + PSM2 set-ups of most dVRK labs), an RCM orientation pointing the shaft into
the workspace, and a reported reference frame ``ref`` (ECM-tip-like: the dVRK camera convention, a few mm
and degrees away from the camera, different per arm). The true hand-eye transform is then
``T_cam_base = T_cam_rcm @ inv(T_ref_rcm)`` (``docs/conventions.md``: ``T_cam_base`` maps the frame of
``api_cp_data`` into the left OpenCV camera).

Per video, each arm follows a smooth random trajectory (PCHIP through random waypoints at random times,
with pauses and a little tremor): the wrist through random points in the view at 60-200 mm depth, in front
of the tissue; roll, wrist pitch/yaw and jaw through random articulations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.interpolate import PchipInterpolator

from surgcalib.arms import ARM_NUMBERS
from surgcalib.data.synth.camera import StereoRig
from surgcalib.data.synth.tissue import Tissue
from surgcalib.geometry.se3 import invert, make_T, so3_exp
from surgcalib.kinematics import PSM

#: The right-hand instrument (SurgPose's PSM1); every other arm (PSM3, PSM2) is placed as the left-hand one.
RIGHT_HAND_ARM = "PSM1"
#: dVRK camera frame from the OpenCV camera frame (docs/conventions.md).
T_DVRK_CV = np.diag([-1.0, -1.0, 1.0, 1.0])
#: Distance RCM -> wrist-pitch axis is q3 + this (Classic PSM + LND 400006; dvrk-kinematics.md).
SHAFT_OFFSET = -0.0156
#: Frame rate of SurgPose videos (the twin's default).
FPS = 30.0


@dataclass(frozen=True)
class ArmSetup:
    """One arm's fixed placement for a session.

    Attributes:
        name: "PSM1", "PSM2" or "PSM3".
        label: mask value (the arm's number).
        T_cam_rcm: ``[4, 4]`` true RCM (PSM base) frame in the left OpenCV camera.
        T_ref_rcm: ``[4, 4]`` the RCM in the reported reference frame (what the dVRK's SUJ chain says).
        T_cam_base: ``[4, 4]`` true hand-eye transform (reported frame -> left camera).
        side: +1 for the right-hand instrument (image right), -1 for the left-hand one.
        roll_centre: roll q4 (rad) that turns the dotted side towards the camera at the workspace centre.
    """

    name: str
    label: int
    T_cam_rcm: np.ndarray
    T_ref_rcm: np.ndarray
    T_cam_base: np.ndarray
    side: float
    roll_centre: float

    def to_dict(self) -> dict:
        return {"label": self.label, "T_cam_base": self.T_cam_base.tolist(), "T_ref_rcm": self.T_ref_rcm.tolist(),
                "T_cam_rcm": self.T_cam_rcm.tolist(), "hand": "right" if self.side > 0 else "left"}


def forward(psm: PSM, q: np.ndarray, jaw: np.ndarray) -> dict[str, np.ndarray]:
    """FK of ``q [N, 6]``, ``jaw [N]`` relative to the RCM, as numpy: frames, parts, keypoints, T_rcm_tip."""
    pose = psm.forward(torch.as_tensor(q, dtype=torch.float64), torch.as_tensor(jaw, dtype=torch.float64))
    return {"frames": pose.frames.numpy(), "parts": pose.parts.numpy(), "keypoints": pose.keypoints.numpy(),
            "T_rcm_tip": pose.T_rcm_tip.numpy()}


def joints_to_point(p_rcm: np.ndarray) -> tuple[float, float, float]:
    """``(q1, q2, q3)`` that put the wrist-pitch point at ``p_rcm`` (RCM frame, m)."""
    r = float(np.linalg.norm(p_rcm))
    q2 = float(-np.arcsin(np.clip(p_rcm[1] / r, -1, 1)))
    q1 = float(np.arctan2(p_rcm[0], -p_rcm[2]))
    return q1, q2, r - SHAFT_OFFSET


def setup_arm(name: str, psm: PSM, rig: StereoRig, rng: np.random.Generator, workspace_depth: float) -> ArmSetup:
    """Place one arm: RCM outside the view on its side, oriented into the workspace; draw its ref frame."""
    side = 1.0 if name == RIGHT_HAND_ARM else -1.0
    az = side * np.deg2rad(rng.uniform(36.0, 50.0))
    el = np.deg2rad(rng.uniform(-28.0, -8.0))
    dist = rng.uniform(0.10, 0.15)
    d = np.array([np.tan(az), np.tan(el), 1.0])
    p_rcm = dist * d / np.linalg.norm(d)
    centre = np.array([side * rng.uniform(0.0, 0.015), rng.uniform(-0.01, 0.01), workspace_depth])
    z = -(centre - p_rcm) / np.linalg.norm(centre - p_rcm)
    a = rng.normal(size=3)
    x = a - z * (a @ z)
    x /= np.linalg.norm(x)
    T_cam_rcm = make_T(np.stack([x, np.cross(z, x), z], axis=1), p_rcm)
    # the reported reference: dVRK camera convention, a few degrees and millimetres off the camera
    R_err = so3_exp(np.deg2rad(rng.uniform(2.0, 6.0)) * _unit(rng.normal(size=3)))
    t_err = rng.uniform(0.004, 0.012) * _unit(rng.normal(size=3))
    T_cam_ref = make_T(R_err, t_err) @ invert(T_DVRK_CV)
    T_ref_rcm = invert(T_cam_ref) @ T_cam_rcm
    # roll that shows the dotted (+x4) side to the camera at the workspace centre
    q1, q2, q3 = joints_to_point(invert(T_cam_rcm)[:3, :3] @ centre + invert(T_cam_rcm)[:3, 3])
    rolls = np.linspace(-np.pi, np.pi, 73)
    q = np.zeros((len(rolls), 6))
    q[:, 0], q[:, 1], q[:, 2], q[:, 3] = q1, q2, q3, rolls
    shaft = T_cam_rcm @ forward(psm, q, np.zeros(len(rolls)))["frames"][:, 4]
    facing = -np.einsum("ni,ni->n", shaft[:, :3, 0], shaft[:, :3, 3] / np.linalg.norm(shaft[:, :3, 3], axis=1)[:, None])
    roll_centre = float(rolls[np.argmax(facing)])
    return ArmSetup(name=name, label=ARM_NUMBERS[name], T_cam_rcm=T_cam_rcm, T_ref_rcm=T_ref_rcm,
                    T_cam_base=T_cam_ref, side=side, roll_centre=roll_centre)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _times(rng: np.random.Generator, t0: float, t1: float, lo: float, hi: float) -> np.ndarray:
    """Waypoint times (s) covering ``[t0, t1]`` at random intervals of ``lo..hi`` seconds."""
    ts = [t0 - rng.uniform(0.0, hi)]
    while ts[-1] <= t1 + hi:
        ts.append(ts[-1] + rng.uniform(lo, hi))
    return np.array(ts)


def _pchip(ts: np.ndarray, vals: np.ndarray, t: np.ndarray, rng: np.random.Generator, hold: float) -> np.ndarray:
    """Smooth interpolation through ``vals [K, D]`` at ``ts``; some waypoints are held for a while."""
    tt, vv = [ts[0]], [vals[0]]
    for k in range(1, len(ts)):
        tt.append(ts[k])
        vv.append(vals[k])
        if rng.uniform() < hold and k < len(ts) - 1:
            dt = rng.uniform(0.2, 0.7)
            tt.append(ts[k] + dt)
            vv.append(vals[k])
            ts[k + 1:] += dt
    return PchipInterpolator(np.array(tt), np.array(vv), axis=0)(t)


def _tremor(rng: np.random.Generator, n: int, std: np.ndarray, cutoff_frames: float = 12.0) -> np.ndarray:
    """Low-pass noise ``[n, D]`` with standard deviation ``std`` (a hand's tremor on the master)."""
    white = rng.standard_normal((n + 64, len(std)))
    k = np.exp(-0.5 * (np.arange(-32, 33) / (cutoff_frames / 2.5)) ** 2)
    k /= np.sqrt((k**2).sum())
    out = np.stack([np.convolve(white[:, j], k, mode="same") for j in range(len(std))], 1)[32:32 + n]
    return out * std


def _shrink(x: np.ndarray, factor: float) -> np.ndarray:
    """``x [N, D]`` drawn towards its mean by ``factor`` (1: unchanged)."""
    if factor == 1.0:
        return x
    c = x.mean(axis=0)
    return c + factor * (x - c)


def trajectory(arm: ArmSetup, psm: PSM, rig: StereoRig, tissue: Tissue, t_frames: np.ndarray,
               rng: np.random.Generator, fps: float = FPS, amplitude: float = 1.0, articulation: float = 1.0,
               speed: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """True joints ``[N, 6]`` and jaw ``[N]`` at frame times ``t_frames`` (frames at ``fps``, may start below 0).

    The motion is defined in seconds, so a lower ``fps`` shows a longer stretch of the same kind of motion
    in the same number of frames (e.g. 6 fps: what every 5th frame of a 30 fps video shows).

    The wrist-pitch point visits random points of the view (the arm's own side favoured) 60-200 mm deep
    and at least 25 mm in front of the tissue; insertion stays within 0.07-0.21 m. ``amplitude`` and
    ``articulation`` draw the wrist point's joints (q1-q3) and the roll/pitch/yaw towards their means
    over the frames (little motion); ``speed`` plays the motion faster.
    """
    t = np.asarray(t_frames, float) / fps * speed
    tremor_cutoff = 12.0 * fps / FPS  # 0.4 s, in frames
    W, H = rig.size
    K = rig.K_left
    T_rcm_cam = invert(arm.T_cam_rcm)
    ts = _times(rng, t[0], t[-1], 0.9, 2.6)
    pts = []
    u_lo, u_hi = (0.40, 0.92) if arm.side > 0 else (0.08, 0.60)
    while len(pts) < len(ts):
        u, v = rng.uniform(u_lo, u_hi) * W, rng.uniform(0.15, 0.85) * H
        ray = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
        far = float(tissue.depth_at(np.array([ray[0] * 0.2]), np.array([ray[1] * 0.2]))[0]) - 0.025
        z = rng.uniform(0.06, max(min(0.20, far), 0.065))
        p = T_rcm_cam[:3, :3] @ (ray * z) + T_rcm_cam[:3, 3]
        q1, q2, q3 = joints_to_point(p)
        if 0.07 <= q3 <= 0.21 and abs(q1) < 1.3 and abs(q2) < 0.85:
            pts.append((q1, q2, q3))
    arm_q = _shrink(_pchip(ts, np.array(pts), t, rng, 0.3), amplitude)
    arm_q += _tremor(rng, len(t), np.array([0.002, 0.002, 0.0004]), tremor_cutoff)
    ts2 = _times(rng, t[0], t[-1], 0.6, 2.2)
    n2 = len(ts2)
    roll = arm.roll_centre + rng.uniform(-1.5, 1.5, n2)
    pitch = rng.uniform(-0.95, 0.95, n2)
    yaw = rng.uniform(-0.85, 0.85, n2)
    closed = rng.uniform(size=n2) < 0.35
    jaw = np.where(closed, rng.uniform(0.0, 0.04, n2), rng.uniform(0.12, 1.05, n2))
    art = _pchip(ts2, np.stack([roll, pitch, yaw, jaw], 1), t, rng, 0.3)
    art[:, :3] = _shrink(art[:, :3], articulation)
    art += _tremor(rng, len(t), np.array([0.01, 0.01, 0.01, 0.005]), tremor_cutoff)
    q = np.concatenate([arm_q, art[:, :3]], axis=1)
    q[:, 4] = np.clip(q[:, 4], -1.3, 1.3)
    q[:, 5] = np.clip(q[:, 5], -1.3, 1.3)
    return q, np.clip(art[:, 3], 0.0, 1.2)
