"""The stereo camera of a recording: ``StereoCalibrationDVRK.ini``, resizing, and the R vs Rᵀ decision.

Geometry follows ``docs/conventions.md``: OpenCV camera frames, ``X_right = R @ X_left + T`` (metres),
distortion in OpenCV order ``(k1, k2, p1, p2, k3[, k4, k5, k6])``, pixel centres at integer coordinates.
The ini (a MATLAB stereo-calibrator export) stores ``T`` in millimetres and may store ``R`` transposed
relative to OpenCV; :func:`decide_rotation` settles that from labelled keypoint pairs.
"""

from __future__ import annotations

import configparser
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from surgcalib.errors import DataError

INI_NAME = "StereoCalibrationDVRK.ini"


@dataclass(frozen=True)
class StereoCamera:
    """A calibrated stereo pair at one image size (``docs/conventions.md``).

    Attributes:
        K_left, K_right: ``[3, 3]`` intrinsics at :attr:`size`.
        dist_left, dist_right: ``[D]`` OpenCV distortion (D = 5 or 8); zeros once images are undistorted.
        R: ``[3, 3]`` and T: ``[3]`` (m): ``X_right = R @ X_left + T``.
        size: ``(width, height)`` in pixels.
    """

    K_left: np.ndarray
    dist_left: np.ndarray
    K_right: np.ndarray
    dist_right: np.ndarray
    R: np.ndarray
    T: np.ndarray
    size: tuple[int, int]

    @property
    def P_left(self) -> np.ndarray:
        """``[3, 4]`` ``K_left [I | 0]`` (undistorted pixel coordinates)."""
        return self.K_left @ np.hstack([np.eye(3), np.zeros((3, 1))])

    @property
    def P_right(self) -> np.ndarray:
        """``[3, 4]`` ``K_right [R | T]`` (undistorted pixel coordinates)."""
        return self.K_right @ np.hstack([self.R, self.T.reshape(3, 1)])

    @property
    def baseline(self) -> float:
        """Distance between the two optical centres (m)."""
        return float(np.linalg.norm(self.R.T @ self.T))

    def resized(self, size: tuple[int, int]) -> StereoCamera:
        """The same cameras for images resized to ``size = (W', H')`` (anisotropic allowed).

        ``fx' = sx fx``, ``cx' = sx (cx + 0.5) - 0.5`` and likewise in y; distortion unchanged.
        """
        sx = size[0] / self.size[0]
        sy = size[1] / self.size[1]
        return replace(self, K_left=scale_K(self.K_left, sx, sy), K_right=scale_K(self.K_right, sx, sy),
                       size=(int(size[0]), int(size[1])))

    def undistorted(self) -> StereoCamera:
        """The cameras of undistorted images (same ``K``, zero distortion)."""
        return replace(self, dist_left=np.zeros_like(self.dist_left),
                       dist_right=np.zeros_like(self.dist_right))

    def with_rotation(self, R: np.ndarray) -> StereoCamera:
        """A copy with ``R`` replaced (used by the R vs Rᵀ decision)."""
        return replace(self, R=np.asarray(R, dtype=np.float64))

    def to_dict(self) -> dict:
        """JSON-friendly description (lists; metres)."""
        return {"size": list(self.size), "K_left": self.K_left.tolist(), "dist_left": self.dist_left.tolist(),
                "K_right": self.K_right.tolist(), "dist_right": self.dist_right.tolist(),
                "R": self.R.tolist(), "T_m": self.T.tolist()}


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """``[3, 3]`` intrinsics for an image resized by ``(sx, sy)``, pixel-centre rule (conventions.md)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    out[1, 1] *= sy
    out[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return out


def _get(section: configparser.SectionProxy, key: str, path: Path) -> float:
    if key not in section:
        raise DataError(f"{path}: [{section.name}] has no '{key}'")
    text = section[key].strip().rstrip(";")
    try:
        value = float(text)
    except ValueError as exc:
        raise DataError(f"{path}: [{section.name}] {key} = {section[key]!r} is not a number") from exc
    if not np.isfinite(value):
        raise DataError(f"{path}: [{section.name}] {key} is not finite")
    return value


def _intrinsics(section: configparser.SectionProxy, path: Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    fx, fy = _get(section, "fc_x", path), _get(section, "fc_y", path)
    cx, cy = _get(section, "cc_x", path), _get(section, "cc_y", path)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    for i in range(5):
        if f"kc_{i}" not in section:
            raise DataError(f"{path}: [{section.name}] has no 'kc_{i}' (expected kc_0..kc_4 at least)")
    # OpenCV's rational terms k4..k6: any of kc_5..kc_7 may be written, a missing one is 0; all of them 0
    # is the plain 5-term model
    dist = np.array([_get(section, f"kc_{i}", path) if f"kc_{i}" in section else 0.0 for i in range(8)])
    if not dist[5:].any():
        dist = dist[:5]
    size = (int(round(_get(section, "res_x", path))), int(round(_get(section, "res_y", path))))
    return K, dist, size


def read_stereo_ini(path: Path) -> StereoCamera:
    """Read ``StereoCalibrationDVRK.ini`` at its own resolution (``res_x x res_y``), ``R`` as written.

    Raises:
        DataError: missing file, section or key, a non-numeric value, differing left/right resolutions,
            or an ``R`` that is not a rotation.
    """
    if not path.is_file():
        raise DataError(f"{path}: file not found (the stereo calibration of this recording)")
    parser = configparser.ConfigParser(inline_comment_prefixes=(";", "#"))
    parser.optionxform = str  # keep key case
    try:
        parser.read(path, encoding="utf-8-sig")  # a byte-order mark, as Windows editors write, is not a header
    except (configparser.Error, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: malformed ini: {exc}") from exc
    for name in ("StereoLeft", "StereoRight"):
        if name not in parser:
            raise DataError(f"{path}: missing section [{name}]")
    K_l, d_l, size_l = _intrinsics(parser["StereoLeft"], path)
    K_r, d_r, size_r = _intrinsics(parser["StereoRight"], path)
    if size_l != size_r:
        raise DataError(f"{path}: left resolution {size_l} differs from right {size_r}")
    right = parser["StereoRight"]
    R = np.array([_get(right, f"R_{i}", path) for i in range(9)]).reshape(3, 3)
    if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R.T @ R - np.eye(3)).max() > 1e-3:
        raise DataError(f"{path}: [StereoRight] R_0..R_8 is not a rotation matrix (RᵀR ≠ I or det ≠ 1)")
    T = np.array([_get(right, f"T_{i}", path) for i in range(3)]) / 1000.0  # mm -> m
    return StereoCamera(K_l, d_l, K_r, d_r, R, T, size_l)


def epipolar_error_px(camera: StereoCamera, uv_left: np.ndarray, uv_right: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance (px) of labelled pairs under ``camera``'s ``R, T``.

    Args:
        uv_left, uv_right: ``[M, 2]`` corresponding pixels (distorted, at ``camera.size``).

    Returns:
        ``[M]`` mean of the left-to-line and right-to-line distances, in pixels of the respective images.
    """
    xl = cv2.undistortPoints(uv_left.reshape(-1, 1, 2).astype(np.float64), camera.K_left, camera.dist_left)
    xr = cv2.undistortPoints(uv_right.reshape(-1, 1, 2).astype(np.float64), camera.K_right, camera.dist_right)
    xl = np.concatenate([xl.reshape(-1, 2), np.ones((len(uv_left), 1))], axis=1)
    xr = np.concatenate([xr.reshape(-1, 2), np.ones((len(uv_right), 1))], axis=1)
    t = camera.T
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ camera.R
    line_r = xl @ E.T  # lines in the right image: xrᵀ E xl = 0
    line_l = xr @ E
    algebraic = np.abs(np.sum(xr * line_r, axis=1))
    d_r = algebraic / np.maximum(np.hypot(line_r[:, 0], line_r[:, 1]), 1e-12) * camera.K_right[0, 0]
    d_l = algebraic / np.maximum(np.hypot(line_l[:, 0], line_l[:, 1]), 1e-12) * camera.K_left[0, 0]
    return 0.5 * (d_l + d_r)


@dataclass(frozen=True)
class RotationDecision:
    """Whether the ini's ``R`` or its transpose is the OpenCV ``R``, and the evidence.

    Attributes:
        choice: ``"R"`` (as written) or ``"R^T"``.
        epipolar_px_R, epipolar_px_RT: median symmetric epipolar error (px, raw size) of the labelled
            pairs under each reading (NaN when there were no pairs).
        n_pairs: number of labelled left/right pairs used.
    """

    choice: str
    epipolar_px_R: float
    epipolar_px_RT: float
    n_pairs: int

    def describe(self) -> str:
        """One line for reports."""
        if self.n_pairs == 0:
            return "stereo R: no labelled left/right pairs; R used as written in the ini (undecided)"
        return (f"stereo R: chose {self.choice} (median epipolar error {self.epipolar_px_R:.2f} px as written, "
                f"{self.epipolar_px_RT:.2f} px transposed; {self.n_pairs} labelled pairs)")


def decide_rotation(camera: StereoCamera, uv_left: np.ndarray, uv_right: np.ndarray
                    ) -> tuple[StereoCamera, RotationDecision]:
    """Pick ``R`` or ``Rᵀ`` by the median epipolar error of labelled pairs ``[M, 2]`` (raw pixels)."""
    ok = np.all(np.isfinite(uv_left), axis=1) & np.all(np.isfinite(uv_right), axis=1)
    uv_left, uv_right = uv_left[ok], uv_right[ok]
    if len(uv_left) == 0:
        return camera, RotationDecision("R", float("nan"), float("nan"), 0)
    e_R = float(np.median(epipolar_error_px(camera, uv_left, uv_right)))
    flipped = camera.with_rotation(camera.R.T)
    e_RT = float(np.median(epipolar_error_px(flipped, uv_left, uv_right)))
    if e_RT < e_R:
        return flipped, RotationDecision("R^T", e_R, e_RT, len(uv_left))
    return camera, RotationDecision("R", e_R, e_RT, len(uv_left))
