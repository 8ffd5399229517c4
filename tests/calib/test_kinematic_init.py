"""Global PnP over all frames, per-frame refinement from its prior, the rounds and the insertion fit vs known truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from surgcalib.calib.config import InitConfig
from surgcalib.calib.global_pnp import global_pnp
from surgcalib.calib.handeye import fit_hand_eye
from surgcalib.calib.insertion import corrected_kinematics, fit_insertion, insertion_directions
from surgcalib.calib.kinematic_init import jaw_pivots, kinematic_init
from surgcalib.calib.pnp import PnPInit
from surgcalib.calib.prior import init_from_prior, kinematic_prior
from surgcalib.errors import ShapeError
from surgcalib.geometry.se3 import so3_exp

CFG = InitConfig()


def _rot_err_deg(A, B):
    c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def _scene(synth, n, seed, q_true_offset=None):
    """Truth with a reported frame: ``cp = T_ref_rcm · T_rcm_tip(q_rep)``, ``T_cam_ref = T_cam_rcm · T_ref_rcm^-1``.

    ``q_true_offset``: ``[n, 6]`` true joints minus reported ones (the images show the true joints).
    """
    g = synth(n, seed)
    rng = np.random.default_rng(seed + 7)
    T_ref_rcm = np.eye(4)
    T_ref_rcm[:3, :3] = so3_exp(torch.tensor(rng.normal(0, 1.0, 3))).numpy()
    T_ref_rcm[:3, 3] = rng.normal(0, 0.2, 3)
    q_rep = g.q if q_true_offset is None else g.q - q_true_offset
    cp = T_ref_rcm @ g.psm.forward(torch.as_tensor(q_rep), torch.as_tensor(g.jaw)).T_rcm_tip.numpy()
    T_cam_ref = g.T_cam_rcm @ np.linalg.inv(T_ref_rcm)
    return g, q_rep, cp, T_cam_ref


def test_global_pnp_recovers_T_cam_ref_with_swaps_outliers_and_missing(synth):
    g, q, cp, T_cam_ref = _scene(synth, 120, seed=3)
    rng = np.random.default_rng(1)
    uv = g.uv + rng.normal(0, 0.5, g.uv.shape)
    sw = rng.random(len(uv)) < 0.05
    uv[sw] = uv[sw][:, [0, 1, 2, 4, 3, 5, 6]]  # swapped tip labels
    bad = rng.random(uv.shape[:2]) < 0.10
    uv[bad] += rng.uniform(30, 150, (int(bad.sum()), 2)) * rng.choice([-1, 1], (int(bad.sum()), 2))
    uv[rng.random(uv.shape[:2]) < 0.3] = np.nan  # hidden dots / tips
    glob = global_pnp(g.psm, cp, q, g.jaw, uv, g.K, CFG)
    assert _rot_err_deg(glob.T_cam_ref, T_cam_ref) < 0.1
    assert np.linalg.norm(glob.T_cam_ref[:3, 3] - T_cam_ref[:3, 3]) < 0.5e-3
    assert glob.rms_px < 1.5
    # the gross outliers are rejected, and the swapped frames (with both tips labelled) are found
    assert not (glob.inliers & bad).any()
    both = np.isfinite(uv[:, [3, 4]]).all((1, 2)) & ~bad[:, [3, 4]].any(1)
    assert np.array_equal(glob.swapped[both], sw[both])
    assert glob.inliers.shape == (120, 7) and glob.per_frame_rms.shape == (120,)


def test_init_from_prior_noise_free_equals_truth(synth):
    g, q, cp, T_cam_ref = _scene(synth, 30, seed=4)
    uv = g.uv.copy()
    uv[::3, :3] = np.nan  # a few frames with only tips + dots 6/7, others complete
    glob = global_pnp(g.psm, cp, q, g.jaw, uv, g.K, CFG)
    res = init_from_prior(g.psm, glob.T_cam_ref, cp, q, g.jaw, uv, g.K, CFG)
    init = res.init
    assert isinstance(init, PnPInit) and init.ok.all()
    np.testing.assert_allclose(init.T_cam_shaft, g.T_cam_shaft, atol=1e-6)
    np.testing.assert_allclose(res.T_prior, g.T_cam_shaft, atol=1e-6)
    assert np.nanmax(init.rms_px) < 1e-3
    # the prior alone, from the true T_cam_ref
    np.testing.assert_allclose(kinematic_prior(g.psm, T_cam_ref, cp, q, g.jaw), g.T_cam_shaft, atol=1e-9)


def test_refinement_improves_over_a_perturbed_kinematic_prior(synth):
    n = 60
    rng = np.random.default_rng(5)
    # the images show joints that differ from the reported ones (yaw/pitch ~0.6 deg, insertion ~1.5 mm)
    off = np.zeros((n, 6))
    off[:, :2] = rng.normal(0, 0.01, (n, 2))
    off[:, 2] = rng.normal(0, 1.5e-3, n)
    g, q_rep, cp, T_cam_ref = _scene(synth, n, seed=6, q_true_offset=off)
    uv = g.uv + rng.normal(0, 0.5, g.uv.shape)
    uv[:, 5:] = np.nan  # only the five common keypoints
    glob = global_pnp(g.psm, cp, q_rep, g.jaw, uv, g.K, CFG)
    init = init_from_prior(g.psm, glob.T_cam_ref, cp, q_rep, g.jaw, uv, g.K, CFG)
    prior_t = np.linalg.norm(init.T_prior[:, :3, 3] - g.T_cam_shaft[:, :3, 3], axis=1)
    ref_t = np.linalg.norm(init.init.T_cam_shaft[:, :3, 3] - g.T_cam_shaft[:, :3, 3], axis=1)
    assert init.refined.mean() > 0.8
    assert np.median(ref_t) < 0.6 * np.median(prior_t)
    rot = [_rot_err_deg(a, b) for a, b in zip(init.init.T_cam_shaft, g.T_cam_shaft)]
    assert np.median(rot) < 2.0  # the roll does not flip
    # refine=False is the prior alone
    prior_only = init_from_prior(g.psm, glob.T_cam_ref, cp, q_rep, g.jaw, uv, g.K, CFG, refine=False)
    np.testing.assert_allclose(prior_only.init.T_cam_shaft, init.T_prior)
    assert not prior_only.refined.any()


def test_bad_shapes_raise(synth):
    g, q, cp, _ = _scene(synth, 10, seed=0)
    with pytest.raises(ShapeError, match=r"kp2d: expected \[10, 7, 2\]"):
        global_pnp(g.psm, cp, q, g.jaw, g.uv[:, :5], g.K, CFG)
    with pytest.raises(ShapeError, match=r"cp: expected \[10, 4, 4\]"):
        global_pnp(g.psm, cp[:9], q, g.jaw, g.uv, g.K, CFG)
    with pytest.raises(ShapeError, match=r"joints: expected \[N, 6\]"):
        init_from_prior(g.psm, np.eye(4), cp, q[:, :5], g.jaw, g.uv, g.K, CFG)
    with pytest.raises(ShapeError, match=r"T_cam_ref: expected \[4, 4\]"):
        kinematic_prior(g.psm, np.eye(3), cp, q)


def test_kinematic_init_rounds_reach_the_hand_eye_fit_of_the_true_poses(synth):
    n = 60
    rng = np.random.default_rng(8)
    off = np.zeros((n, 6))  # non-rigid kinematic error: per-frame yaw/pitch/insertion errors
    off[:, :2] = rng.normal(0, 0.01, (n, 2))
    off[:, 2] = rng.normal(0, 1.5e-3, n)
    g, q_rep, cp, T_cam_ref = _scene(synth, n, seed=9, q_true_offset=off)
    uv = g.uv + rng.normal(0, 0.5, g.uv.shape)
    uv[rng.random(uv.shape[:2]) < 0.3] = np.nan
    res = kinematic_init(g.psm, cp, q_rep, g.jaw, uv, g.K, CFG)
    true_pivots = (g.T_cam_rcm @ g.psm.forward(torch.as_tensor(g.q), torch.as_tensor(g.jaw)).T_rcm_tip.numpy())
    floor = fit_hand_eye(cp[:, :3, 3], true_pivots[:, :3, 3])
    assert res.init.ok.all() and 1 <= res.rounds == len(res.history) <= 5
    assert not res.insertion.accepted and res.insertion.reason == "not estimated"  # 60 frames < 100
    c = cp[:, :3, 3].mean(0)
    at_centroid = lambda T: np.linalg.norm(T[:3, :3] @ c + T[:3, 3] - floor.T_cam_base[:3, :3] @ c  # noqa: E731
                                           - floor.T_cam_base[:3, 3])
    assert _rot_err_deg(res.T_cam_ref, floor.T_cam_base) < 1.0 and at_centroid(res.T_cam_ref) < 1e-3
    # ... where the 2D global fit alone is further off (the error is not rigid)
    assert at_centroid(res.glob.T_cam_ref) > 2 * at_centroid(res.T_cam_ref)
    # the prior of the last round is that of the returned transform
    np.testing.assert_allclose(res.T_prior, kinematic_prior(g.psm, res.T_cam_ref, cp, q_rep, g.jaw))
    assert jaw_pivots(g.psm, res.init).shape == (n, 3)


def test_distorted_labels_are_undistorted_first(synth):
    g, q, cp, T_cam_ref = _scene(synth, 40, seed=10)
    dist = np.array([-0.2, 0.05, 0.001, -0.001, 0.0])
    P = cv2.undistortPoints(g.uv.reshape(-1, 1, 2), g.K, None)  # normalised coordinates
    X = np.concatenate([P.reshape(-1, 2), np.ones((len(P.reshape(-1, 2)), 1))], 1)
    uv_d = cv2.projectPoints(X, np.zeros(3), np.zeros(3), g.K, dist)[0].reshape(g.uv.shape)
    glob = global_pnp(g.psm, cp, q, g.jaw, uv_d, g.K, CFG, dist)
    assert _rot_err_deg(glob.T_cam_ref, T_cam_ref) < 0.01
    assert np.linalg.norm(glob.T_cam_ref[:3, 3] - T_cam_ref[:3, 3]) < 1e-5


def test_insertion_directions_and_corrected_kinematics_match_the_forward_kinematics(synth):
    g, q, cp, _ = _scene(synth, 12, seed=4)
    T_ref_rcm = cp @ np.linalg.inv(g.psm.forward(torch.as_tensor(q), torch.as_tensor(g.jaw)).T_rcm_tip.numpy())
    u = insertion_directions(g.psm, cp, q, g.jaw)
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-6)  # q3 is a prismatic joint (m/m)
    d = 4e-3
    q2 = q.copy()
    q2[:, 2] += d
    cp2 = T_ref_rcm @ g.psm.forward(torch.as_tensor(q2), torch.as_tensor(g.jaw)).T_rcm_tip.numpy()
    np.testing.assert_allclose(cp[:, :3, 3] + d * u, cp2[:, :3, 3], atol=1e-9)
    cp_c, q_c = corrected_kinematics(g.psm, cp, q, g.jaw, d)
    np.testing.assert_allclose(cp_c, cp2, atol=1e-9)
    np.testing.assert_allclose(q_c, q2)
    bad = cp.copy()
    bad[3] = np.nan
    assert np.isnan(insertion_directions(g.psm, bad, q, g.jaw)[3]).all()


INS = InitConfig(insertion_min_frames=1)  # the insertion correction estimated on any number of frames


def _pivots(g):
    return (g.T_cam_rcm @ g.psm.forward(torch.as_tensor(g.q), torch.as_tensor(g.jaw)).T_rcm_tip.numpy())[:, :3, 3]


def test_fit_insertion_recovers_and_accepts_a_constant_insertion_error(synth):
    n = 80
    off = np.zeros((n, 6))
    off[:, 2] = 5e-3  # the true insertion is 5 mm deeper than reported
    g, q_rep, cp, T_cam_ref = _scene(synth, n, seed=11, q_true_offset=off)
    rng = np.random.default_rng(2)
    p_cam = _pivots(g) + rng.normal(0, 0.2e-3, (n, 3))
    u = insertion_directions(g.psm, cp, q_rep, g.jaw)
    fit, est = fit_insertion(cp[:, :3, 3], u, p_cam, prior_mm=20.0)
    assert est.accepted and est.offset_m == est.estimate_m and abs(est.offset_m - 5e-3) < 0.5e-3
    assert est.ci_m[0] < 5e-3 < est.ci_m[1] and est.cv_gain_m2 > 2 * est.cv_se_m2
    assert est.reason.startswith("identified")
    assert _rot_err_deg(fit.T_cam_base, T_cam_ref) < 0.3
    c = cp[:, :3, 3].mean(0)
    err = np.linalg.norm(fit.T_cam_base[:3, :3] @ c + fit.T_cam_base[:3, 3] - T_cam_ref[:3, :3] @ c - T_cam_ref[:3, 3])
    assert err < 0.5e-3
    rigid = fit_hand_eye(cp[:, :3, 3], p_cam)  # the rigid fit alone cannot absorb it
    assert rigid.rms > 2 * fit.rms
    # with no insertion error there is nothing to identify: no correction, the rigid fit
    rigid_cam = cp[:, :3, 3] @ T_cam_ref[:3, :3].T + T_cam_ref[:3, 3] + rng.normal(0, 0.2e-3, (n, 3))
    fit0, est0 = fit_insertion(cp[:, :3, 3], u, rigid_cam, prior_mm=20.0)
    assert not est0.accepted and est0.offset_m == 0.0 and est0.reason.startswith("not identified")
    np.testing.assert_allclose(fit0.T_cam_base, fit_hand_eye(cp[:, :3, 3], rigid_cam).T_cam_base)


def _joint_error_scene(synth, offset, n=60, seed=12, gain=(0.0, 0.0)):
    """``n`` frames whose reported joints are off by the constant ``offset [3]`` (q1, q2 rad; q3 m) and by
    ``gain`` times the q1/q2 readings, plus 3 mrad noise on q1/q2; labels with 0.5 px noise."""
    rng = np.random.default_rng(5)
    off = np.zeros((n, 6))
    off[:, :3] = offset
    off[:, :2] += np.asarray(gain) * synth(n, seed).q[:, :2]  # the true joints of the scene below
    off[:, :2] += rng.normal(0, 0.003, (n, 2))
    g, q_rep, cp, _ = _scene(synth, n, seed=seed, q_true_offset=off)
    return g, q_rep, cp, g.uv + rng.normal(0, 0.5, g.uv.shape)


def test_kinematic_init_with_insertion_removes_the_depth_bias_of_a_constant_q3_error(synth):
    g, q_rep, cp, uv = _joint_error_scene(synth, [0.0, 0.0, 6e-3])
    true_piv = _pivots(g)
    ray = true_piv / np.linalg.norm(true_piv, axis=1, keepdims=True)
    bias = {}
    for cfg in (CFG, INS):
        res = kinematic_init(g.psm, cp, q_rep, g.jaw, uv, g.K, cfg)
        bias[cfg is INS] = abs(float(((jaw_pivots(g.psm, res.init) - true_piv) * ray).sum(1).mean()))
        assert res.insertion.accepted == (cfg is INS)
    assert abs(res.insertion.offset_m - 6e-3) < 1.5e-3
    assert bias[True] < 0.5 * bias[False]


@pytest.mark.parametrize(("offset", "gain"), [([0.035, -0.035, 0.0], (0.0, 0.0)), ([0.0, 0.05, 0.0], (0.0, 0.0)),
                                              ([0.0, 0.0, 0.0], (0.1, 0.1)), ([0.0, 0.04, 0.0], (0.15, 0.0))])
def test_a_q1_q2_error_with_exact_insertion_gives_no_insertion_correction(synth, offset, gain):
    # a gain error of q1/q2 (1-3 deg over the workspace) moves the pivots as an insertion error would, to
    # first order: a free insertion fit takes 8-13 mm from it
    g, q_rep, cp, uv = _joint_error_scene(synth, offset, gain=gain)
    res = kinematic_init(g.psm, cp, q_rep, g.jaw, uv, g.K, INS)
    assert not res.insertion.accepted and res.insertion.offset_m == 0.0, res.insertion
    np.testing.assert_allclose(res.T_prior, kinematic_prior(g.psm, res.T_cam_ref, cp, q_rep, g.jaw))


def test_kinematic_init_keeps_the_global_fit_when_the_motion_is_a_line(synth):
    g, _, _, _ = _scene(synth, 20, seed=13)
    q = np.repeat(g.q[:1], 20, axis=0)
    q[:, 2] = np.linspace(0.10, 0.13, 20)  # insertion only: the tip moves along one line
    q[:, 3:] += np.random.default_rng(0).normal(0, 0.3, (20, 3))  # the wrist still turns
    pose = g.psm.forward(torch.as_tensor(q), torch.as_tensor(g.jaw))
    Tcr = torch.as_tensor(g.T_cam_rcm)
    kp = (pose.keypoints @ Tcr[:3, :3].T + Tcr[:3, 3]).numpy()
    uv = kp[..., :2] / kp[..., 2:3] * g.K[[0, 1], [0, 1]] + g.K[:2, 2]
    cp = pose.T_rcm_tip.numpy()  # reported frame = RCM frame
    res = kinematic_init(g.psm, cp, q, g.jaw, uv, g.K, INS)
    assert res.history == [] and res.rounds == 0 and res.fit is None and res.insertion.offset_m == 0.0
    np.testing.assert_allclose(res.T_cam_ref, res.glob.T_cam_ref)
    assert _rot_err_deg(res.T_cam_ref, g.T_cam_rcm) < 0.5  # the 2D fit sees every keypoint's direction


def test_kinematic_init_rounds_run_until_the_change_is_below_the_tolerance(synth):
    g, q_rep, cp, uv = _joint_error_scene(synth, [0.0, 0.0, 6e-3])
    one = kinematic_init(g.psm, cp, q_rep, g.jaw, uv, g.K, InitConfig(insertion_min_frames=1, rounds=1))
    assert len(one.history) == 1 == one.rounds
    res = kinematic_init(g.psm, cp, q_rep, g.jaw, uv, g.K,
                         InitConfig(insertion_min_frames=1, rounds=40, round_tol_mm=0.02, round_tol_deg=0.01))
    assert res.rounds == len(res.history) < 40
    dR, dt = res.history[-1]
    assert dR < 0.01 and dt < 0.02
