"""The right view (``views: stereo``): its projection through the stereo extrinsics, the gradients of its
terms, what it changes on a tiny twin (depth along the ray), and ``views: left`` left untouched."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.losses import keypoint_chamfer, ray_depth_loss, ray_offsets
from surgcalib.calib.observations import render_camera, silhouette_size
from surgcalib.calib.pipeline import calibrate, right_view_inputs
from surgcalib.calib.problem import (
    LOSS_KEYPOINTS,
    N_PARAMS,
    ArmObservations,
    ArmProblem,
)
from surgcalib.calib.stereo import RightView, T_right_left, resolve_views
from surgcalib.data import load_recording
from surgcalib.errors import ConfigError, DataError
from surgcalib.geometry.se3 import so3_exp
from surgcalib.instrument import procedural
from surgcalib.kinematics import PSM

SIZE = (160, 128)
SMALL = {"render_size": list(SIZE), "threads": 1, "model": {"n_gaussians": 1000, "size_factor": 1.0},
         "phase1": {"epochs": 2, "steps": 4}, "phase2": {"max_iters": 6, "patience": 2},
         "optim": {"batch_size": 12}, "handeye": {"select": False}}
"""Shrunken config with a model whose silhouette is ~1.2x too large: the left image alone then places every
pose too far along its ray (the apparent size), which the right view's depth corrects."""
K_WORK = np.array([[830.0, 0.0, 320.0], [0.0, 830.0, 256.0], [0.0, 0.0, 1.0]])
K_RIGHT = np.array([[835.0, 0.0, 318.0], [0.0, 833.0, 259.0], [0.0, 0.0, 1.0]])
R_STEREO = so3_exp(torch.tensor([0.01, -0.03, 0.004], dtype=torch.float64)).numpy()
T_STEREO = np.array([-0.0052, 0.0001, 0.0003])


def _problem(n: int = 3, seed: int = 0, with_right_mask: bool = False) -> ArmProblem:
    """A problem of ``n`` frames with the shaft 10-14 cm in front of the camera (masks empty)."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = so3_exp(torch.tensor([2.2, 0.3, 0.1]) + torch.tensor(rng.normal(0, 0.2, 3))).numpy()
        T[i, :3, 3] = [rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.10, 0.14)]
    W, H = SIZE
    zeros = torch.zeros(n, H, W)
    obs = ArmObservations(np.arange(n), torch.as_tensor(T), torch.as_tensor(rng.uniform(-0.3, 0.3, (n, 3))),
                          torch.full((n, 7, 2), float("nan"), dtype=torch.float64), zeros, torch.ones(n, H, W))
    model = procedural(n_gaussians=400, seed=0)
    cam = render_camera(K_WORK, (640, 512), SIZE)
    right = RightView(render_camera(K_RIGHT, (640, 512), SIZE), torch.as_tensor(T_right_left(R_STEREO, T_STEREO)),
                      torch.full((n, 7, 2), float("nan"), dtype=torch.float64),
                      zeros.clone() if with_right_mask else None, torch.ones(n, H, W) if with_right_mask else None)
    return ArmProblem(model, PSM.classic_lnd(), cam, obs, CalibConfig().loss, right=right)


def test_right_projection_is_the_left_point_moved_by_R_T():
    prob = _problem()
    idx, x = torch.arange(3), torch.zeros(3, N_PARAMS, dtype=torch.float64)
    x[:, :3] = 0.001
    uv = prob.project_keypoints(idx, x, "right").numpy()
    p_left = prob.psm.keypoints_from_paper(prob.paper_pose(idx, x)).numpy()
    K = prob.right.K.numpy()
    ref, _ = cv2.projectPoints(p_left.reshape(-1, 3), cv2.Rodrigues(R_STEREO)[0], T_STEREO, K, None)
    np.testing.assert_allclose(uv.reshape(-1, 2), ref.reshape(-1, 2), atol=1e-6)
    # the left view is unchanged by the right view's presence
    ref_l, _ = cv2.projectPoints(p_left.reshape(-1, 3), np.zeros(3), np.zeros(3), prob.K.numpy(), None)
    np.testing.assert_allclose(prob.project_keypoints(idx, x).numpy().reshape(-1, 2), ref_l.reshape(-1, 2), atol=1e-6)


def test_right_keypoint_term_gradient_matches_finite_differences():
    prob = _problem(n=2, seed=1)
    idx = torch.arange(2)
    x0 = torch.zeros(2, N_PARAMS, dtype=torch.float64)
    with torch.no_grad():  # observed right keypoints a few px off the model's projection
        obs = prob.project_keypoints(idx, x0, "right") + torch.tensor([[4.0, -3.0]], dtype=torch.float64)
    x = (x0 + 1e-4).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda x_: keypoint_chamfer(prob.project_keypoints(idx, x_, "right"), obs, ids=LOSS_KEYPOINTS), (x,),
        eps=1e-7, atol=1e-6)


def test_depth_term_measures_along_the_ray_and_its_gradient_matches_finite_differences():
    prob = _problem(n=2, seed=4)
    idx, x0 = torch.arange(2), torch.zeros(2, N_PARAMS, dtype=torch.float64)
    with torch.no_grad():
        kp = prob.psm.keypoints_from_paper(prob.paper_pose(idx, x0))
    ray = kp / kp.norm(dim=-1, keepdim=True)
    side = torch.linalg.cross(ray, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand_as(ray))
    tri = kp + 0.003 * ray  # 3 mm farther along the ray
    tri[1, 3:5] = tri[1, [4, 3]]  # the tips' order does not matter
    tri[0, 2] = float("nan")  # a pivot seen in one view only
    off = ray_offsets(kp, tri)
    np.testing.assert_allclose(off[1].numpy(), -0.003, atol=1e-9)
    assert torch.isnan(off[0, 0]) and torch.allclose(off[0, 1:], torch.full((2,), -0.003, dtype=torch.float64))
    lateral = ray_offsets(kp, kp + 0.002 * side)  # 2 mm to the side: nothing along the ray (to 2nd order)
    assert lateral.abs().max() < 5e-5
    tri = tri + 0.002 * side
    x = (x0 + 1e-4).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda x_: ray_depth_loss(prob.psm.keypoints_from_paper(prob.paper_pose(idx, x_)), tri, 0.002), (x,),
        eps=1e-7, atol=1e-6)


def test_right_silhouette_gradient_matches_finite_differences():
    """d L_silh_right / d (shaft translation) by autograd through the renderer vs a central difference."""
    prob = _problem(n=1, seed=2, with_right_mask=True)
    idx = torch.arange(1)
    x0 = torch.zeros(1, N_PARAMS, dtype=torch.float64)
    with torch.no_grad():  # the right mask: the model's own silhouette 1 mm off along x
        shifted = x0.clone()
        shifted[0, 0] = 0.001
        prob.right.mask[:] = prob.render(idx, shifted, view="right").alpha.round()
    assert prob.right.mask.sum() > 50
    x = x0.clone().requires_grad_(True)
    prob.losses(idx, x)["silh_right"].sum().backward()
    h = 2e-4
    for k in range(3):
        xp, xm = x0.clone(), x0.clone()
        xp[0, k], xm[0, k] = h, -h
        with torch.no_grad():
            fd = (prob.losses(idx, xp)["silh_right"] - prob.losses(idx, xm)["silh_right"]).item() / (2 * h)
        assert x.grad[0, k].item() == pytest.approx(fd, rel=0.25, abs=2.0), (k, x.grad[0, k].item(), fd)


def test_right_view_adds_terms_and_leaves_the_left_ones_exactly():
    prob = _problem(n=2, seed=3, with_right_mask=True)
    idx, x = torch.arange(2), torch.full((2, N_PARAMS), 1e-3, dtype=torch.float64)
    stereo = prob.losses(idx, x, with_iou=True)
    assert {"silh_right", "kpt_right", "iou_right"} <= set(stereo)
    prob.use_right = False  # phase 1 without the right render: its keypoints stay
    assert "silh_right" not in prob.losses(idx, x) and "kpt_right" in prob.losses(idx, x)
    r_stereo, _ = prob.residuals(idx, x)
    prob.right = None
    bare = prob.losses(idx, x, with_iou=True)
    assert set(bare) == {"silh", "kpt", "joint", "total", "iou"}
    for k in set(bare) - {"total"}:
        assert torch.equal(stereo[k], bare[k]), k
    r_bare, _ = prob.residuals(idx, x)
    assert torch.equal(r_stereo[:, :r_bare.shape[1] - 3], r_bare[:, :-3])  # left residuals first, joints last
    assert torch.equal(r_stereo[:, -3:], r_bare[:, -3:])


def test_right_silhouette_at_a_lower_size_reads_the_same_and_keeps_the_keypoints():
    """``stereo.render_scale``: the right silhouette rendered and compared at half the size gives L_silh
    within a few per cent of the full-size one (normalised by the mask's area); the right keypoints are
    still projected at the render size."""
    full = _problem(n=2, seed=5, with_right_mask=True)
    half_size = silhouette_size(SIZE, 0.5)
    assert half_size == (SIZE[0] // 2, SIZE[1] // 2)
    r = full.right
    half = _problem(n=2, seed=5)
    half.right = RightView(render_camera(K_RIGHT, (640, 512), half_size), r.T_right_left, r.kp,
                           torch.zeros(2, half_size[1], half_size[0]), torch.ones(2, half_size[1], half_size[0]),
                           K_keypoints=r.K)
    idx, x0 = torch.arange(2), torch.zeros(2, N_PARAMS, dtype=torch.float64)
    shifted = x0.clone()
    shifted[:, 0] = 0.0015
    with torch.no_grad():  # each size's right mask: the model's own silhouette 1.5 mm off along x
        for prob in (full, half):
            prob.right.mask[:] = prob.render(idx, shifted, view="right").alpha.round()
        assert half.render(idx, x0, view="right").alpha.shape == (2, half_size[1], half_size[0])
        l_full, l_half = full.losses(idx, x0), half.losses(idx, x0)
    assert (l_full["silh_right"] > 0.1).all()
    np.testing.assert_allclose(l_half["silh_right"].numpy(), l_full["silh_right"].numpy(), rtol=0.1)
    assert torch.equal(half.project_keypoints(idx, x0, "right"), full.project_keypoints(idx, x0, "right"))
    assert torch.equal(l_half["silh"], l_full["silh"])
    with pytest.raises(ConfigError, match="render_scale"):
        CalibConfig().updated({"stereo": {"render_scale": 1.5}})


def test_resolve_views_rules(twin_recording):
    rec = load_recording(twin_recording, 0, size=(320, 256), undistort=True)
    masks = lambda n: rec.mask(n, "right")
    st, why = resolve_views("auto", "surgcalib", rec, rec.kp_right, masks)
    assert st is not None and "right masks and right keypoints" in why
    np.testing.assert_allclose(st.T_right_left[:3, :3], rec.camera.R)
    assert resolve_views("left", "surgcalib", rec, rec.kp_right, masks)[0] is None
    assert resolve_views("auto", "pnp-kabsch", rec, rec.kp_right, masks)[0] is None
    assert resolve_views("auto", "surgcalib", rec, None, None)[0] is None
    with pytest.raises(DataError, match="masks_right"):
        resolve_views("stereo", "surgcalib", rec, None, None)
    with pytest.raises(ConfigError, match="surgcalib method"):
        resolve_views("stereo", "pnp-kabsch", rec, rec.kp_right, masks)
    with pytest.raises(ConfigError, match="views"):
        CalibConfig(views="both")


def test_right_view_defaults_follow_the_left_views_source(twin_recording):
    """The recording's right labels and masks_right/ stand in only for a left view that is the recording's
    own: a calibration from detections and predicted masks does not take the right view's ground truth."""
    rec = load_recording(twin_recording, 0, size=(320, 256), undistort=True)
    cfg = CalibConfig()
    st, _ = right_view_inputs(rec, cfg, (None, None), None, None)
    assert st is not None and st.mask_fn is not None and st.kp is not None
    detections, predicted = rec.kp_left.copy(), lambda n: rec.mask(n, "left")
    st, why = right_view_inputs(rec, cfg, (detections, predicted), None, None)
    assert st is None and why["views"] == "left"
    st, _ = right_view_inputs(rec, cfg, (None, predicted), None, None)
    assert st is not None and st.mask_fn is None and st.kp is not None


# --------------------------------------------------------------------------------------------- tiny twin
def _truth(root, arm):
    gt = json.loads((root / "000000" / "ground_truth.json").read_text())["arms"][arm]
    q, jaw = torch.tensor(gt["frames"]["joints"]), torch.tensor(gt["frames"]["jaw"])
    return (torch.tensor(gt["T_cam_rcm"]) @ PSM.classic_lnd().forward(q, jaw).T_rcm_tip)[:, :3, 3].numpy()


def _run(root, views):
    rec = load_recording(root, 0, size=(320, 256), undistort=True)
    cfg = CalibConfig().updated({**SMALL, "views": views})
    return calibrate(rec, cfg, arms=["PSM1"], frames="0:24:2").arms["PSM1"]


@pytest.fixture(scope="module")
def runs(twin_recording):
    return {v: _run(twin_recording, v) for v in ("left", "stereo")}


def test_stereo_reduces_the_along_ray_error_of_the_refined_pivots(twin_recording, runs):
    true = _truth(twin_recording, "PSM1")
    bias = {}
    for views, r in runs.items():
        used = r.frames[r.used]
        ray = true[used] / np.linalg.norm(true[used], axis=1, keepdims=True)
        bias[views] = float(((r.pivots["phase2"] - true[used]) * ray).sum(1).mean())
    assert runs["stereo"].init_summary["views"]["views"] == "stereo"
    assert runs["stereo"].renders > runs["left"].renders
    assert bias["left"] > 0.0015, bias  # the too-large model: about 2 mm too far
    assert abs(bias["stereo"]) < 0.5 * bias["left"], bias


def test_views_left_is_the_run_without_right_observations(twin_recording, runs, tmp_path):
    root = tmp_path / "left_only"
    shutil.copytree(twin_recording / "000000", root / "000000")
    shutil.rmtree(root / "000000" / "masks_right")
    (root / "000000" / "keypoints_right.yaml").unlink()
    bare = _run(root, "auto")
    assert bare.init_summary["views"]["views"] == "left"
    np.testing.assert_array_equal(bare.T_cam_base, runs["left"].T_cam_base)
    np.testing.assert_array_equal(bare.pivots["phase2"], runs["left"].pivots["phase2"])
