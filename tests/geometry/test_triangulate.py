"""Two-view triangulation vs cv2.triangulatePoints and the known points."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from surgcalib.errors import ShapeError
from surgcalib.geometry import projection_matrix, reprojection_errors, triangulate_points

D = torch.float64


@pytest.fixture
def stereo(cam):
    """A SurgPose-like stereo pair: P1 = K [I|0], P2 = K [R|T], 5 mm baseline, slight vergence."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.0, -0.03, 0.002]).as_matrix()
    T[:3, 3] = [-0.005, 0.0001, 0.0002]
    return projection_matrix(cam.K), projection_matrix(cam.K, T)


def project_np(P, X):
    x = (P @ np.concatenate([X, np.ones((len(X), 1))], axis=1).T).T
    return x[:, :2] / x[:, 2:]


def test_linear_matches_cv2_with_noise(rng, stereo, points_in_view):
    P1, P2 = stereo
    X = points_in_view(200)
    uv1 = project_np(P1, X) + rng.normal(scale=0.5, size=(200, 2))
    uv2 = project_np(P2, X) + rng.normal(scale=0.5, size=(200, 2))
    Xh = cv2.triangulatePoints(P1, P2, uv1.T, uv2.T)
    X_cv = (Xh[:3] / Xh[3]).T
    X_ours = triangulate_points(torch.from_numpy(P1), torch.from_numpy(P2), torch.from_numpy(uv1),
                                torch.from_numpy(uv2))
    np.testing.assert_allclose(X_ours.numpy(), X_cv, atol=1e-9, rtol=1e-7)


def test_exact_data_recovers_points_and_refinement_helps(rng, stereo, points_in_view):
    P1, P2 = (torch.from_numpy(P) for P in stereo)
    X = points_in_view(300)
    uv1, uv2 = project_np(stereo[0], X), project_np(stereo[1], X)
    exact = triangulate_points(P1, P2, torch.from_numpy(uv1), torch.from_numpy(uv2), refine=True)
    np.testing.assert_allclose(exact.numpy(), X, atol=1e-10)
    n1, n2 = (torch.from_numpy(uv + rng.normal(scale=1.0, size=uv.shape)) for uv in (uv1, uv2))
    lin = triangulate_points(P1, P2, n1, n2)
    ref = triangulate_points(P1, P2, n1, n2, refine=True)

    def cost(Y):
        return reprojection_errors(P1, Y, n1) ** 2 + reprojection_errors(P2, Y, n2) ** 2

    # LM never increases a point's reprojection error, and it reaches the minimum scipy finds.
    assert (cost(ref) <= cost(lin) + 1e-12).all()
    assert cost(ref).sum() < cost(lin).sum()
    for i in range(5):
        sol = least_squares(lambda Y: np.concatenate([project_np(stereo[0], Y[None])[0] - n1[i].numpy(),
                                                      project_np(stereo[1], Y[None])[0] - n2[i].numpy()]),
                            lin[i].numpy(), xtol=1e-15, ftol=1e-15, gtol=1e-15)
        np.testing.assert_allclose(ref[i].numpy(), sol.x, atol=1e-10)


def test_nan_pixels_give_nan_rows_and_batches_work(stereo, points_in_view):
    P1, P2 = (torch.from_numpy(P) for P in stereo)
    X = points_in_view(6)
    uv1 = torch.from_numpy(project_np(stereo[0], X))
    uv2 = torch.from_numpy(project_np(stereo[1], X))
    uv1[1] = float("nan")
    uv2[4, 0] = float("nan")
    for refine in (False, True):
        out = triangulate_points(P1, P2, uv1, uv2, refine=refine)
        assert torch.isnan(out[[1, 4]]).all()
        np.testing.assert_allclose(out[[0, 2, 3, 5]].numpy(), X[[0, 2, 3, 5]], atol=1e-10)
    batched = triangulate_points(P1.expand(2, 3, 4), P2, torch.stack([uv1, uv1]), torch.stack([uv2, uv2]))
    assert batched.shape == (2, 6, 3)


def test_refined_triangulation_is_differentiable(stereo, points_in_view):
    P1, P2 = (torch.from_numpy(P) for P in stereo)
    X = points_in_view(3)
    uv1 = torch.from_numpy(project_np(stereo[0], X)).requires_grad_(True)
    uv2 = torch.from_numpy(project_np(stereo[1], X)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: triangulate_points(P1, P2, a, b), (uv1, uv2))
    # The refined point's gradient (one implicit Gauss-Newton step) is exact at consistent pixels.
    assert torch.autograd.gradcheck(lambda a, b: triangulate_points(P1, P2, a, b, refine=True), (uv1, uv2))


def test_bad_triangulation_inputs_raise(stereo):
    P1, P2 = (torch.from_numpy(P) for P in stereo)
    with pytest.raises(ShapeError, match=r"P2: expected shape \[\.\.\., 3, 4\], got \[3, 3\]"):
        triangulate_points(P1, P2[:, :3], torch.zeros(4, 2, dtype=D), torch.zeros(4, 2, dtype=D))
    with pytest.raises(ShapeError, match="expected the same number of points"):
        triangulate_points(P1, P2, torch.zeros(4, 2, dtype=D), torch.zeros(5, 2, dtype=D))
