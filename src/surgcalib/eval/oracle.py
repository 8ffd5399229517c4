"""The oracle floor and the error of a calibration against it (twin recordings only).

No single rigid transform can absorb insertion offsets or cable stretch, so the best achievable
``T_cam_base`` is the rigid transform fitted (Kabsch, no scale) on the **true** end-effector positions in
the camera vs the **reported** ones, over every evaluated frame of every video. Constant q1/q2 offsets are
a rotation about the RCM, so this transform also absorbs them: comparing a calibration with the twin's
nominal transform would blame it for what it rightly absorbed.

The calibration error is then the rotation angle between the two transforms (deg) and the distance (mm)
between where they map the **centroid of the workspace** (mean reported end-effector position): the
reference frame's origin is far away, where a small rotation error becomes a meaningless translation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surgcalib.geometry.registration import kabsch_umeyama
from surgcalib.geometry.se3 import rotation_angle


@dataclass(frozen=True)
class OracleFit:
    """Best rigid ``T_cam_base`` for one arm given the truth.

    Attributes:
        T_cam_base: ``[4, 4]`` the oracle transform (m).
        rms_mm: RMS residual of the fit (mm): the part of the reported kinematics no rigid map explains.
        centroid_base: ``[3]`` mean reported end-effector position (m, reported frame).
        n_points: frames used.
    """

    T_cam_base: np.ndarray
    rms_mm: float
    centroid_base: np.ndarray
    n_points: int


def fit_oracle(reported_ee: np.ndarray, true_ee_cam: np.ndarray) -> OracleFit:
    """Kabsch-Umeyama of ``reported_ee [n, 3]`` (reported frame) onto ``true_ee_cam [n, 3]`` (camera), m."""
    ok = np.isfinite(reported_ee).all(axis=1) & np.isfinite(true_ee_cam).all(axis=1)
    src, dst = reported_ee[ok], true_ee_cam[ok]
    fit = kabsch_umeyama(src, dst)
    return OracleFit(np.asarray(fit.T, dtype=np.float64), float(fit.rms) * 1000.0, src.mean(axis=0), int(ok.sum()))


@dataclass(frozen=True)
class TransformError:
    """Error of a ``T_cam_base`` against the oracle transform."""

    rotation_deg: float
    translation_mm: float

    def to_dict(self) -> dict[str, float]:
        """metrics.json form."""
        return {"rotation_deg": self.rotation_deg, "translation_mm_at_centroid": self.translation_mm}


def transform_error(T: np.ndarray, oracle: OracleFit) -> TransformError:
    """Rotation (deg) and translation at the workspace centroid (mm) of ``T`` vs ``oracle``."""
    # geodesic angle from the quaternion: arccos of the trace loses ~1e-6 deg to rounding at 0
    angle = float(np.degrees(rotation_angle(T[:3, :3], oracle.T_cam_base[:3, :3])))
    c = oracle.centroid_base
    p = T[:3, :3] @ c + T[:3, 3]
    q = oracle.T_cam_base[:3, :3] @ c + oracle.T_cam_base[:3, 3]
    return TransformError(angle, float(np.linalg.norm(p - q)) * 1000.0)
