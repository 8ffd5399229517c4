"""Classical hand-eye baselines recover a known T_cam_base / T_tip_tool and refuse degenerate input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from surgcalib.calib.axxb import METHODS, classical_hand_eye
from surgcalib.errors import ConfigError, DataError


def _T(rvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    T[:3, 3] = t
    return T


def _angle_deg(R: np.ndarray, R_ref: np.ndarray) -> float:
    return float(np.rad2deg(np.linalg.norm(cv2.Rodrigues(R.T @ R_ref)[0])))


@pytest.fixture
def world():
    """Known transforms and 20 random measured_cp poses around a dVRK-like workspace."""
    rng = np.random.default_rng(3)
    T_cam_base = _T([0.4, -2.6, 0.3], [0.05, -0.02, 0.15])
    T_tip_tool = _T([0.1, 0.2, -0.3], [0.002, -0.001, 0.008])
    T_base_tip = np.stack([_T(rng.uniform(-0.8, 0.8, 3), rng.uniform(-0.05, 0.05, 3)) for _ in range(20)])
    T_cam_tool = T_cam_base @ T_base_tip @ T_tip_tool
    return T_cam_base, T_tip_tool, T_base_tip, T_cam_tool


@pytest.mark.parametrize("method", METHODS)
def test_exact_recovery(world, method):
    T_cam_base, T_tip_tool, T_base_tip, T_cam_tool = world
    res = classical_hand_eye(T_base_tip, T_cam_tool, method)
    assert res.method == method
    np.testing.assert_allclose(res.T_cam_base, T_cam_base, atol=1e-6)
    np.testing.assert_allclose(res.T_tip_tool, T_tip_tool, atol=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_small_noise_small_error(world, method):
    T_cam_base, T_tip_tool, T_base_tip, _ = world
    rng = np.random.default_rng(7)
    noise = np.stack([_T(rng.normal(0, np.deg2rad(0.1), 3), rng.normal(0, 0.0002, 3)) for _ in T_base_tip])
    T_cam_tool = T_cam_base @ T_base_tip @ T_tip_tool @ noise  # 0.1 deg / 0.2 mm per pose
    res = classical_hand_eye(T_base_tip, T_cam_tool, method)
    assert _angle_deg(res.T_cam_base[:3, :3], T_cam_base[:3, :3]) < 0.2
    assert np.linalg.norm(res.T_cam_base[:3, 3] - T_cam_base[:3, 3]) < 1.5e-3
    assert np.linalg.norm(res.T_tip_tool[:3, 3] - T_tip_tool[:3, 3]) < 1.5e-3


def test_pure_translations_raise(world):
    T_cam_base, T_tip_tool, T_base_tip, _ = world
    moved = np.repeat(T_base_tip[:1], len(T_base_tip), axis=0)
    moved[:, :3, 3] += np.random.default_rng(0).uniform(-0.03, 0.03, (len(moved), 3))
    with pytest.raises(DataError, match="at least two different axes"):
        classical_hand_eye(moved, T_cam_base @ moved @ T_tip_tool, "tsai")


def test_one_rotation_axis_raises(world):
    T_cam_base, T_tip_tool, _, _ = world
    poses = np.stack([_T([0.0, 0.0, a], [0.01 * a, 0.0, 0.1]) for a in np.linspace(-0.8, 0.8, 10)])
    with pytest.raises(DataError, match="at most one axis"):
        classical_hand_eye(poses, T_cam_base @ poses @ T_tip_tool, "park")


def test_bad_inputs(world):
    _, _, T_base_tip, T_cam_tool = world
    with pytest.raises(DataError, match=r"T_base_tip: expected poses of shape \[N, 4, 4\]"):
        classical_hand_eye(T_base_tip[:, :3], T_cam_tool, "tsai")
    with pytest.raises(DataError, match="must be paired"):
        classical_hand_eye(T_base_tip, T_cam_tool[:-1], "tsai")
    with pytest.raises(DataError, match="at least 3 pose pairs"):
        classical_hand_eye(T_base_tip[:2], T_cam_tool[:2], "tsai")
    bad = T_cam_tool.copy()
    bad[4, 0, 3] = np.nan
    with pytest.raises(DataError, match="T_cam_tool: 1 poses hold NaN"):
        classical_hand_eye(T_base_tip, bad, "tsai")
    skew = T_cam_tool.copy()
    skew[2, :3, :3] *= 1.1
    with pytest.raises(DataError, match="T_cam_tool: pose 2 is not a rigid transform"):
        classical_hand_eye(T_base_tip, skew, "tsai")
    with pytest.raises(ConfigError, match="expected one of tsai"):
        classical_hand_eye(T_base_tip, T_cam_tool, "kabsch")


def test_a_solver_failure_or_a_reflection_is_a_data_error(world, monkeypatch):
    import surgcalib.calib.axxb as axxb

    _, _, A, B = world

    def fails(*args, **kwargs):
        raise cv2.error("determinant(R) is null")

    monkeypatch.setattr(axxb.cv2, "calibrateHandEye", fails)
    with pytest.raises(DataError, match="OpenCV found no solution"):
        classical_hand_eye(A, B, "andreff")
    flip = np.diag([1.0, 1.0, -1.0])
    monkeypatch.setattr(axxb.cv2, "calibrateHandEye", lambda *a, **k: (flip, np.zeros((3, 1))))
    with pytest.raises(DataError, match="reflection"):
        classical_hand_eye(A, B, "park")
