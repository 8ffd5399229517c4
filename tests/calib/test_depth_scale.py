"""The common depth scale: recovered where the estimated pivots are too far by a factor, refused where not."""

from __future__ import annotations

import numpy as np
import torch

from surgcalib.calib.depth_scale import fit_with_depth_scale, identify_scale, scale_with_rotation
from surgcalib.calib.handeye import fit_hand_eye
from surgcalib.geometry.se3 import so3_exp


def _pivots(n=120, seed=0, spread=0.02):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.tensor([0.4, -0.3, 0.2], dtype=torch.float64)).numpy()
    T[:3, 3] = [0.01, -0.01, 0.12]
    t = np.linspace(0, 6 * np.pi, n)
    p_base = spread * np.stack([np.sin(t), np.cos(0.7 * t), np.sin(0.3 * t + 1)], 1)
    return T, p_base, p_base @ T[:3, :3].T + T[:3, 3], rng


def test_scale_with_a_known_rotation_is_exact():
    T, p, c, _ = _pivots()
    assert abs(scale_with_rotation(p @ T[:3, :3].T, 1.07 * c) - 1.07) < 1e-9


def test_a_gain_error_of_the_readings_is_not_taken_for_a_scale():
    """Pivots whose lateral motion is 8 % too large (a q1/q2 gain error) look like a depth scale unless the
    gain's displacement is fitted beside it."""
    T, p, c, rng = _pivots(seed=6)
    gain_dir = np.stack([np.stack([p[:, 0], np.zeros(len(p)), np.zeros(len(p))], 1),
                         np.stack([np.zeros(len(p)), p[:, 1], np.zeros(len(p))], 1)], axis=1)  # [N, 2, 3]
    p_err = p + 0.08 * gain_dir[:, 0] + 0.08 * gain_dir[:, 1]  # the reported pivots carry the gain error
    noisy = c + rng.normal(0, 0.0003, c.shape)
    fooled = identify_scale(p_err, noisy, T[:3, :3])
    told_apart = identify_scale(p_err, noisy, T[:3, :3], confounders=gain_dir)
    assert fooled.accepted and not told_apart.accepted, (fooled.reason, told_apart.reason)


def test_a_common_depth_factor_is_identified_and_removed():
    T, p, c, rng = _pivots()
    p_cam = 1.05 * c + rng.normal(0, 0.0004, c.shape)  # 5 % too far, 0.4 mm noise
    fit, est = fit_with_depth_scale(p, p_cam)
    assert est.accepted and abs(est.scale - 1.05) < 0.01, est.reason
    err_t = np.linalg.norm(fit.T_cam_base[:3, 3] - T[:3, 3])
    err_rigid = np.linalg.norm(fit_hand_eye(p, p_cam).T_cam_base[:3, 3] - T[:3, 3])
    assert err_t < 0.2 * err_rigid and err_t < 0.001


def test_no_scale_without_evidence():
    _, p, c, rng = _pivots(seed=1)
    T, p, c, rng = _pivots(seed=1)
    R = T[:3, :3]
    est = identify_scale(p, c + rng.normal(0, 0.0005, c.shape), R)
    assert not est.accepted and est.scale == 1.0 and "contains 1" in est.reason
    _, p, c, rng = _pivots(seed=2, spread=0.001)  # a still clip: 1 mm of motion says nothing about scale
    est = identify_scale(p, 1.03 * c + rng.normal(0, 0.0005, c.shape), R)
    assert not est.accepted and est.scale == 1.0
    assert not identify_scale(p[:10], c[:10], R).accepted
    fit, est = fit_with_depth_scale(p, 1.05 * c + rng.normal(0, 0.0002, c.shape))
    assert not est.accepted and "not estimated" in est.reason


def test_a_line_of_motion_is_enough_for_the_scale():
    T, p, c, rng = _pivots(seed=3)
    p_line = np.stack([np.linspace(-0.015, 0.015, len(p)), np.zeros(len(p)), np.zeros(len(p))], 1)
    c_line = p_line @ T[:3, :3].T + T[:3, 3]
    est = identify_scale(p_line, 1.06 * c_line + rng.normal(0, 0.0004, c.shape), T[:3, :3])
    assert est.accepted and abs(est.scale - 1.06) < 0.01, est.reason
