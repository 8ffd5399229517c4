"""The jaw length measured against the kinematics: recovered where the real jaws differ, kept where not."""

from __future__ import annotations

import numpy as np
import torch

from surgcalib.calib.config import InitConfig
from surgcalib.calib.jaw_length import fit_jaw_length, with_jaw_length
from surgcalib.geometry.se3 import so3_exp


def _labels(synth, jaw_length: float, n: int = 80, seed: int = 2):
    """Reported kinematics of the model and the labels of an instrument whose jaws are ``jaw_length`` long."""
    g = synth(n, seed)
    rng = np.random.default_rng(seed)
    T_ref_rcm = np.eye(4)
    T_ref_rcm[:3, :3] = so3_exp(torch.tensor(rng.normal(0, 1.0, 3))).numpy()
    q, jaw = torch.as_tensor(g.q), torch.as_tensor(g.jaw)
    cp = T_ref_rcm @ g.psm.forward(q, jaw).T_rcm_tip.numpy()
    real = with_jaw_length(g.psm, jaw_length)
    kp = real.forward(q, jaw).keypoints.numpy() @ g.T_cam_rcm[:3, :3].T + g.T_cam_rcm[:3, 3]
    uv = kp[..., :2] / kp[..., 2:3] * g.K[[0, 1], [0, 1]] + g.K[:2, 2] + rng.normal(0, 0.5, kp[..., :2].shape)
    return g.psm, cp, g.q, g.jaw, uv, g.K


def test_shorter_real_jaws_are_measured(synth):
    psm, cp, q, jaw, uv, K = _labels(synth, 0.0092)
    est = fit_jaw_length(psm, cp, q, jaw, uv, K, InitConfig())
    assert est.accepted and abs(est.length_m - 0.0092) < 0.0003, est.reason
    assert with_jaw_length(psm, est.length_m).keypoint_local[3, 2] == est.length_m


def test_the_model_length_is_kept_when_it_is_right(synth):
    psm, cp, q, jaw, uv, K = _labels(synth, psm_length := 0.0102)
    est = fit_jaw_length(psm, cp, q, jaw, uv, K, InitConfig())
    assert not est.accepted and est.length_m == psm_length == psm.jaw_length, est.reason


def test_an_insertion_error_is_not_taken_for_a_jaw_length(synth):
    """A constant q3 error biases every block's global fit alike; the per-frame refinements see the true shape."""
    g = synth(120, 2)
    rng = np.random.default_rng(2)
    T_ref_rcm = np.eye(4)
    T_ref_rcm[:3, :3] = so3_exp(torch.tensor(rng.normal(0, 1.0, 3))).numpy()
    q_rep = g.q.copy()
    q_rep[:, 2] -= 0.003  # the reported insertion is 3 mm short; the jaws are the model's
    cp = T_ref_rcm @ g.psm.forward(torch.as_tensor(q_rep), torch.as_tensor(g.jaw)).T_rcm_tip.numpy()
    uv = g.uv + rng.normal(0, 0.5, g.uv.shape)
    est = fit_jaw_length(g.psm, cp, q_rep, g.jaw, uv, g.K, InitConfig())
    assert not est.accepted and est.length_m == g.psm.jaw_length, est.reason
