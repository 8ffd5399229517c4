"""The twin's stereo endoscope: SurgPose-like intrinsics, distortion and extrinsics, and per-pixel rays.

Conventions (``docs/conventions.md``): OpenCV camera frames, ``X_right = R @ X_left + T`` (metres),
distortion in OpenCV order ``(k1, k2, p1, p2, k3, k4, k5, k6)``, pixel centres at integer coordinates,
the pixel-centre rule for resizing. The nominal values are the session printed in
``../shared/docs/surgpose-format.md`` (1400x986); each twin session jitters them a little so that no
calibration can rely on the exact numbers.

The ini is written the way the MATLAB stereo calibrator exports it: ``R_0..R_8`` hold the OpenCV
rotation **transposed** (row-major ``R.T``), ``T_*`` in millimetres.
"""

from __future__ import annotations

import configparser
import io
from dataclasses import dataclass

import cv2
import numpy as np

#: Native SurgPose image size (W, H).
NATIVE_SIZE = (1400, 986)
#: How the ini stores R, recorded in ground_truth.json.
INI_R_CONVENTION = "transposed"

_LEFT = dict(fx=1811.91, fy=1809.64, cx=588.56, cy=477.40,
             kc=(-0.2517, 0.5034, -0.00214, -0.00435, -0.2460, 0.0, 0.0, 0.0))
_RIGHT = dict(fx=1801.71, fy=1796.93, cx=791.76, cy=437.50,
              kc=(-0.2571, 0.1013, 0.00078, 0.00074, 2.5051, 0.0, 0.0, 0.0))
_T_MM = (-5.921, -0.0768, -0.797)


@dataclass(frozen=True)
class StereoRig:
    """A stereo pair at one image size.

    Attributes:
        size: ``(W, H)`` pixels.
        K_left, K_right: ``[3, 3]`` intrinsics.
        dist_left, dist_right: ``[8]`` OpenCV distortion.
        R: ``[3, 3]``, T: ``[3]`` (m) with ``X_right = R @ X_left + T``.
    """

    size: tuple[int, int]
    K_left: np.ndarray
    K_right: np.ndarray
    dist_left: np.ndarray
    dist_right: np.ndarray
    R: np.ndarray
    T: np.ndarray

    def view(self, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(K, dist, R_view_left, t_view_left)`` of one camera: ``X_view = R_view_left X_left + t``."""
        if side == "left":
            return self.K_left, self.dist_left, np.eye(3), np.zeros(3)
        if side == "right":
            return self.K_right, self.dist_right, self.R, self.T
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")

    def project(self, p_left: np.ndarray, side: str) -> np.ndarray:
        """Distorted pixel coordinates ``[N, 2]`` of points ``[N, 3]`` given in the left camera (OpenCV)."""
        K, dist, R, t = self.view(side)
        p = np.asarray(p_left, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros((0, 2))
        uv, _ = cv2.projectPoints(p, cv2.Rodrigues(R)[0], t, K, dist)
        return uv.reshape(-1, 2)

    def to_dict(self) -> dict:
        """JSON-ready description (metres)."""
        return {
            "size": list(self.size),
            "K_left": self.K_left.tolist(), "dist_left": self.dist_left.tolist(),
            "K_right": self.K_right.tolist(), "dist_right": self.dist_right.tolist(),
            "R": self.R.tolist(), "T": self.T.tolist(),
            "convention": "X_right = R @ X_left + T (m); OpenCV frames; distortion (k1,k2,p1,p2,k3,k4,k5,k6)",
            "ini_R": INI_R_CONVENTION + ": the ini's R_0..R_8 are R.T row-major, as MATLAB exports them",
        }


def _K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing by ``(sx, sy)`` with the pixel-centre rule of ``docs/conventions.md``."""
    out = K.copy()
    out[0, 0] *= sx
    out[1, 1] *= sy
    out[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    out[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return out


def _rotvec(w: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))[0]


def surgpose_rig(size: tuple[int, int], rng: np.random.Generator | None = None) -> StereoRig:
    """A SurgPose-like stereo rig at ``size``; ``rng`` jitters it (focal ±1 %, centre ±8 px, ...).

    Args:
        size: ``(W, H)`` of the written images.
        rng: jitter source; ``None`` gives the nominal session of surgpose-format.md.
    """
    W, H = size
    sx, sy = W / NATIVE_SIZE[0], H / NATIVE_SIZE[1]
    cams = []
    for nominal in (_LEFT, _RIGHT):
        fx, fy, cx, cy = nominal["fx"], nominal["fy"], nominal["cx"], nominal["cy"]
        kc = np.array(nominal["kc"], dtype=np.float64)
        if rng is not None:
            f = 1.0 + rng.uniform(-0.01, 0.01)
            fx, fy = fx * f, fy * f * (1.0 + rng.uniform(-0.002, 0.002))
            cx, cy = cx + rng.uniform(-8, 8), cy + rng.uniform(-8, 8)
            kc[:2] *= 1.0 + rng.uniform(-0.05, 0.05, 2)
            kc[2:4] += rng.uniform(-3e-4, 3e-4, 2)
        cams.append((scale_K(_K(fx, fy, cx, cy), sx, sy), kc))
    T = np.array(_T_MM) * 1e-3
    w = np.array([0.004, -0.011, 0.009])  # rad; off-diagonals about 0.01 as in the real session
    if rng is not None:
        T = T + rng.normal(0.0, [0.05e-3, 0.05e-3, 0.1e-3])
        w = w + rng.normal(0.0, 0.002, 3)
    return StereoRig(size=(W, H), K_left=cams[0][0], dist_left=cams[0][1],
                     K_right=cams[1][0], dist_right=cams[1][1], R=_rotvec(w), T=T)


def ini_text(rig: StereoRig) -> str:
    """``StereoCalibrationDVRK.ini`` contents for ``rig`` (MATLAB export: R transposed, T in mm)."""
    cp = configparser.ConfigParser()
    cp.optionxform = str  # keep the keys' case
    W, H = rig.size
    for section, K, kc in (("StereoLeft", rig.K_left, rig.dist_left), ("StereoRight", rig.K_right, rig.dist_right)):
        d = {"res_x": str(W), "res_y": str(H), "fc_x": f"{K[0, 0]:.6f}", "fc_y": f"{K[1, 1]:.6f}",
             "cc_x": f"{K[0, 2]:.6f}", "cc_y": f"{K[1, 2]:.6f}"}
        for i in range(8):
            d[f"kc_{i}"] = f"{kc[i]:.8f}"
        cp[section] = d
    right = cp["StereoRight"]
    for i, r in enumerate(rig.R.T.reshape(-1)):
        right[f"R_{i}"] = f"{r:.10f}"
    for i, t in enumerate(rig.T * 1e3):
        right[f"T_{i}"] = f"{t:.6f}"
    buf = io.StringIO()
    cp.write(buf)
    return buf.getvalue()


def ini_rig(rig: StereoRig) -> StereoRig:
    """The rig as it reads back from :func:`ini_text` (values rounded as written)."""
    cp = configparser.ConfigParser()
    cp.read_string(ini_text(rig))
    cams = []
    for section in ("StereoLeft", "StereoRight"):
        s = cp[section]
        K = _K(*(float(s[k]) for k in ("fc_x", "fc_y", "cc_x", "cc_y")))
        cams.append((K, np.array([float(s[f"kc_{i}"]) for i in range(8)])))
    s = cp["StereoRight"]
    R = np.array([float(s[f"R_{i}"]) for i in range(9)]).reshape(3, 3).T
    T = np.array([float(s[f"T_{i}"]) for i in range(3)]) * 1e-3
    return StereoRig(size=rig.size, K_left=cams[0][0], dist_left=cams[0][1],
                     K_right=cams[1][0], dist_right=cams[1][1], R=R, T=T)


@dataclass(frozen=True)
class RayGrid:
    """One camera's per-pixel rays, for ray casting in the **left** camera frame.

    A point on the ray of pixel ``(v, u)`` is ``origin + z * dirs[v, u]`` where ``z`` is the depth along
    this camera's own optical axis (the view-frame z component of ``dirs`` is 1).

    Attributes:
        side: "left" or "right".
        origin: ``[3]`` camera centre in the left frame.
        dirs: ``[H, W, 3]`` ray directions in the left frame.
        xn, yn: ``[H, W]`` undistorted normalised coordinates in the view frame.
        R_view_left, t_view_left: ``X_view = R X_left + t``.
        col_x, row_y: ``[W, 2]`` / ``[H, 2]`` min/max of xn per column and yn per row (culling).
        r2: ``[H, W]`` float32 ``xn² + yn²`` (vignetting).
    """

    side: str
    origin: np.ndarray
    dirs: np.ndarray
    xn: np.ndarray
    yn: np.ndarray
    R_view_left: np.ndarray
    t_view_left: np.ndarray
    col_x: np.ndarray
    row_y: np.ndarray
    r2: np.ndarray


def undistort_normalised(uv: np.ndarray, K: np.ndarray, dist: np.ndarray, iters: int = 30) -> np.ndarray:
    """Undistorted normalised coordinates ``[N, 2]`` of distorted pixels ``[N, 2]`` (fixed-point iteration).

    The same iteration as OpenCV's ``undistortPoints`` but run to convergence (the residual is checked by
    the tests against ``cv2.projectPoints``).
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = (list(dist) + [0.0] * 8)[:8]
    xd = (uv[:, 0] - K[0, 2]) / K[0, 0]
    yd = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        r2 = x * x + y * y
        radial = (1 + ((k3 * r2 + k2) * r2 + k1) * r2) / (1 + ((k6 * r2 + k5) * r2 + k4) * r2)
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x_new, y_new = (xd - dx) / radial, (yd - dy) / radial
        step = max(np.abs(x_new - x).max(initial=0.0), np.abs(y_new - y).max(initial=0.0))
        x, y = x_new, y_new
        if step < 1e-13:
            break
    return np.stack([x, y], axis=-1)


def ray_grid(rig: StereoRig, side: str) -> RayGrid:
    """Per-pixel rays of one camera of ``rig`` through the distortion model (so images come out distorted)."""
    K, dist, R, t = rig.view(side)
    W, H = rig.size
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    xy = undistort_normalised(np.stack([u.ravel(), v.ravel()], -1), K, dist)
    xn, yn = xy[:, 0].reshape(H, W), xy[:, 1].reshape(H, W)
    d_view = np.stack([xn, yn, np.ones_like(xn)], axis=-1)
    dirs = d_view @ R  # R.T @ d for each pixel
    origin = -R.T @ t
    col_x = np.stack([xn.min(0), xn.max(0)], -1)
    row_y = np.stack([yn.min(1), yn.max(1)], -1)
    return RayGrid(side=side, origin=origin, dirs=np.ascontiguousarray(dirs), xn=xn, yn=yn,
                   R_view_left=R, t_view_left=t, col_x=col_x, row_y=row_y, r2=(xn**2 + yn**2).astype(np.float32))
