"""Hand-written tiny SurgPose-format folders for the loader and evaluation tests.

Independent of the library: projections use OpenCV directly, files are written with PyYAML/configparser
text, so a loader bug cannot hide behind a matching writer bug.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

JAW_LENGTH = 0.0102
#: points of each arm in its measured_cp (tip) frame, by local id 1..7 (m); 4 and 5 are set per frame
LOCAL_POINTS = {1: (0.0, 0.004, -0.018), 2: (0.0045, 0.0028, -0.0091), 3: (-0.00275, 0.0, 0.0),
                6: (0.0045, -0.0028, -0.0091), 7: (0.0, -0.004, -0.018)}


def rot(axis: str, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def make_T(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def tips_local(jaw: float) -> np.ndarray:
    j = max(jaw, 0.0)
    return np.array([[0.0, JAW_LENGTH * np.sin(j / 2), JAW_LENGTH * np.cos(j / 2)],
                     [0.0, -JAW_LENGTH * np.sin(j / 2), JAW_LENGTH * np.cos(j / 2)]])


@dataclass
class TinyScene:
    """Cameras (raw size), per-arm truth and kinematics, ``M`` samples."""

    size: tuple[int, int]
    K_l: np.ndarray
    dist_l: np.ndarray
    K_r: np.ndarray
    dist_r: np.ndarray
    R: np.ndarray
    T: np.ndarray  # m
    T_cam_base: dict[str, np.ndarray]
    cp: dict[str, np.ndarray]  # [M, 4, 4]
    jp: dict[str, np.ndarray]  # [M, 6]
    jaw: dict[str, np.ndarray]  # [M]
    arms: tuple[str, ...] = ("PSM1", "PSM3")
    extra: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(next(iter(self.cp.values())))

    def points_cam(self, arm: str, k: int) -> dict[int, np.ndarray]:
        """SurgPose id -> 3D point in the left camera for kinematics sample ``k``."""
        T = self.T_cam_base[arm] @ self.cp[arm][k]
        off = {"PSM1": 0, "PSM3": 7, "PSM2": 14}[arm]
        local = dict(LOCAL_POINTS)
        tl = tips_local(self.jaw[arm][k])
        local[4], local[5] = tuple(tl[0]), tuple(tl[1])
        return {i + off: T[:3, :3] @ np.asarray(p) + T[:3, 3] for i, p in local.items()}

    def project(self, X: np.ndarray, side: str) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        if side == "left":
            rv, tv, K, d = np.zeros(3), np.zeros(3), self.K_l, self.dist_l
        else:
            rv, tv, K, d = cv2.Rodrigues(self.R)[0].ravel(), self.T, self.K_r, self.dist_r
        uv, _ = cv2.projectPoints(X, rv, tv, K, d)
        return uv.reshape(-1, 2)


def make_scene(n: int = 8, size: tuple[int, int] = (280, 200), distortion: bool = True, seed: int = 0,
               arms: tuple[str, ...] = ("PSM1", "PSM3")) -> TinyScene:
    rng = np.random.default_rng(seed)
    W, H = size
    f = 1.3 * W
    K_l = np.array([[f, 0, W / 2 - 3.2], [0, f * 0.998, H / 2 + 2.1], [0, 0, 1]])
    K_r = np.array([[f * 0.995, 0, W / 2 + 4.5], [0, f * 0.992, H / 2 - 1.4], [0, 0, 1]])
    dist_l = np.array([-0.25, 0.5, -0.002, -0.004, -0.25]) if distortion else np.zeros(5)
    dist_r = np.array([-0.26, 0.1, 0.0008, 0.0007, 2.5]) if distortion else np.zeros(5)
    R = rot("x", 1.5) @ rot("y", -1.0) @ rot("z", 0.8)
    T = np.array([-0.0059, -0.00008, -0.0008])
    T_cam_base, cp, jp, jaw = {}, {}, {}, {}
    for i, arm in enumerate(arms):
        side = 1 if arm == "PSM1" else -1
        T_cam_base[arm] = make_T(rot("y", 10 * side) @ rot("x", -20), [0.01 * side, -0.02, 0.05 + 0.01 * i])
        poses, qs = [], []
        inv = np.linalg.inv(T_cam_base[arm])
        for k in range(n):
            # tip origin about 90-120 mm in front of the camera, jaws pointing away, moving smoothly
            p_cam = np.array([0.012 * side + 0.004 * np.sin(0.5 * k), 0.003 * np.cos(0.4 * k), 0.095 + 0.002 * k])
            R_cam = rot("y", -side * 25 + 3 * np.sin(0.3 * k)) @ rot("x", 35 + 2 * k) @ rot("z", 15 * k)
            poses.append(inv @ make_T(R_cam, p_cam))
            qs.append(rng.uniform(-0.5, 0.5, 6) * [1, 1, 0.1, 1, 1, 1] + [0, 0, 0.12, 0, 0, 0])
        cp[arm] = np.array(poses)
        jp[arm] = np.array(qs)
        jaw[arm] = 0.3 + 0.2 * np.sin(0.7 * np.arange(n) + i)
    return TinyScene(size, K_l, dist_l, K_r, dist_r, R, T, T_cam_base, cp, jp, jaw, tuple(arms))


def labels(scene: TinyScene, side: str, n_images: int, lag: int = 0, round_px: bool = False,
           offset_px: dict[int, tuple[float, float]] | None = None) -> dict[int, dict[int, list[float] | None]]:
    """``{frame: {id: [u, v]}}`` of every arm's points for image frames ``0..n_images-1``."""
    out = {}
    for n in range(n_images):
        k = n + lag
        entry: dict[int, list[float] | None] = {}
        if 0 <= k < scene.n:
            for arm in scene.arms:
                pts = scene.points_cam(arm, k)
                ids = sorted(pts)
                uv = scene.project(np.array([pts[i] for i in ids]), side)
                for i, (u, v) in zip(ids, uv):
                    if offset_px and i in offset_px:
                        u, v = u + offset_px[i][0], v + offset_px[i][1]
                    entry[i] = [float(np.round(u)), float(np.round(v))] if round_px else [float(u), float(v)]
        out[n] = entry
    return out


def ini_text(scene: TinyScene, transpose_R: bool = False, size: tuple[int, int] | None = None) -> str:
    W, H = size or scene.size
    R = scene.R.T if transpose_R else scene.R
    lines = []
    for name, K, d in (("StereoLeft", scene.K_l, scene.dist_l), ("StereoRight", scene.K_r, scene.dist_r)):
        lines += [f"[{name}]", f"res_x={W}", f"res_y={H}", f"fc_x={float(K[0, 0])!r}", f"fc_y={float(K[1, 1])!r}",
                  f"cc_x={float(K[0, 2])!r}", f"cc_y={float(K[1, 2])!r}"]
        lines += [f"kc_{i}={float(v)!r}" for i, v in enumerate(list(d) + [0.0] * (8 - len(d)))]
        if name == "StereoRight":
            lines += [f"R_{i}={float(v)!r}" for i, v in enumerate(R.reshape(-1))]
            lines += [f"T_{i}={float(v) * 1000.0!r}" for i, v in enumerate(scene.T)]
        lines.append("")
    return "\n".join(lines)


def blob_image(size: tuple[int, int], points: np.ndarray, sigma: float = 1.5, background: int = 40) -> np.ndarray:
    """RGB uint8 image with Gaussian blobs centred at ``points [P, 2]`` (pixel-centre coordinates)."""
    W, H = size
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    acc = np.zeros((H, W))
    for u, v in np.asarray(points).reshape(-1, 2):
        if np.isfinite(u):
            acc += np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma**2))
    gray = np.clip(background + 200 * acc, 0, 255).astype(np.uint8)
    return np.stack([gray, gray // 2, gray // 3], axis=-1)


def write_folder(root: Path, scene: TinyScene, video: int = 0, n_images: int | None = None, lag: int = 0,
                 frames: str = "png", flow_style: bool = False, str_keys_kp: bool = False,
                 transpose_R: bool = False, gripper: str | None = "folder", round_px: bool = False,
                 offset_px: dict[int, tuple[float, float]] | None = None, right_offset_px=None) -> Path:
    """Write ``root/{video:06d}`` in the SurgPose layout and return the folder.

    ``frames``: ``"png"`` (``regular/{side}/frame{N}.png``), ``"png-flat"`` (``{side}/``), ``"mp4"``
    (``regular/{side}_video.mp4``) or ``"none"``.
    """
    folder = root / f"{video:06d}"
    folder.mkdir(parents=True, exist_ok=True)
    n_images = scene.n if n_images is None else n_images
    (folder / "StereoCalibrationDVRK.ini").write_text(ini_text(scene, transpose_R))
    for side in ("left", "right"):
        off = offset_px if side == "left" else right_offset_px
        lab = labels(scene, side, n_images, lag, round_px, off)
        if str_keys_kp:
            lab = {str(f): {str(i): v for i, v in e.items()} for f, e in lab.items()}
        (folder / f"keypoints_{side}.yaml").write_text(yaml.dump(lab, default_flow_style=flow_style))
        if frames != "none":
            imgs = []
            for n in range(n_images):
                key = str(n) if str_keys_kp else n
                pts = np.array([v for v in lab[key].values() if v is not None]).reshape(-1, 2)
                imgs.append(blob_image(scene.size, pts))
            write_frames(folder, side, imgs, frames)
    cp = {str(k): {arm: {"R": scene.cp[arm][k][:3, :3].reshape(-1).tolist(), "t": scene.cp[arm][k][:3, 3].tolist()}
                   for arm in scene.arms} for k in range(scene.n)}
    jp = {str(k): {arm: scene.jp[arm][k].tolist() for arm in scene.arms} for k in range(scene.n)}
    (folder / "api_cp_data.yaml").write_text(yaml.dump(cp, default_flow_style=flow_style))
    (folder / "api_jp_data.yaml").write_text(yaml.dump(jp, default_flow_style=flow_style))
    grip = {arm: scene.jaw[arm][1:].tolist() for arm in scene.arms}
    if gripper == "folder":
        (folder / "gripper_angle.yaml").write_text(yaml.dump(grip))
    elif gripper == "root":
        (root / "gripper_angle.yaml").write_text(yaml.dump({f"{video:06d}": grip}))
    return folder


def write_frames(folder: Path, side: str, imgs: list[np.ndarray], layout: str) -> None:
    if layout in ("png", "png-flat"):
        d = folder / ("regular" if layout == "png" else "") / side
        d.mkdir(parents=True, exist_ok=True)
        for n, img in enumerate(imgs):
            cv2.imwrite(str(d / f"frame{n}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    elif layout == "mp4":
        d = folder / "regular"
        d.mkdir(parents=True, exist_ok=True)
        h, w = imgs[0].shape[:2]
        vw = cv2.VideoWriter(str(d / f"{side}_video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
        for img in imgs:
            vw.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        vw.release()
    else:
        raise ValueError(layout)
