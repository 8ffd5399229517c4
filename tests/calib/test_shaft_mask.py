"""The initial shaft turned onto the mask's shaft (calib/shaft_mask.py), on masks drawn from a known pose."""

import cv2
import numpy as np
import pytest
import torch

from surgcalib.calib.pnp import PnPInit
from surgcalib.calib.shaft_mask import (
    _model_direction,
    _turn_about_ray,
    align_to_masks,
    mask_shaft_direction,
)
from surgcalib.geometry.camera import project_rigid_np
from surgcalib.geometry.se3 import so3_exp

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 256.0], [0.0, 0.0, 1.0]])
PIVOT_LOCAL = np.array([0.0, 0.0, 0.0091])  # the jaw pivot, distal of the shaft origin on its axis


def _pose(rng) -> np.ndarray:
    """A shaft pointing into the image from its upper left, its pivot about 12 cm from the camera."""
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.tensor([0.9, -0.6, 0.3]) + torch.tensor(rng.normal(0, 0.1, 3))).numpy()
    T[:3, 3] = [0.01, 0.005, 0.12] - T[:3, :3] @ PIVOT_LOCAL
    return T


def _mask(T: np.ndarray, shaft_m: float = 0.08) -> np.ndarray:
    """This arm's mask: the shaft as a band 8 mm wide over ``shaft_m`` proximal of the origin, and the wrist
    and jaws as a disc round the pivot."""
    m = np.zeros((512, 640), np.uint8)
    a, b = project_rigid_np(T, np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -shaft_m]]), K)
    z = T[2, 3]
    cv2.line(m, tuple(int(v) for v in a.round()), tuple(int(v) for v in b.round()), 1, int(0.008 * K[0, 0] / z))
    piv = project_rigid_np(T, PIVOT_LOCAL, K)
    cv2.circle(m, tuple(int(v) for v in piv.round()), int(0.006 * K[0, 0] / z), 1, -1)
    return m.astype(bool)


def _init(T: np.ndarray) -> PnPInit:
    n = len(T)
    return PnPInit(T, np.zeros(n), np.zeros(n), np.zeros(n), np.ones(n, bool), np.zeros(n), np.full(n, 5),
                   np.full(n, 5), np.zeros(n, bool), np.tile(np.arange(7), (n, 1)), {})


def _angle_deg(d1: np.ndarray, d2: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(d1 @ d2, -1.0, 1.0))))


def test_a_shaft_turned_off_in_the_image_is_turned_back_onto_the_mask():
    rng = np.random.default_rng(0)
    true = np.stack([_pose(rng) for _ in range(4)])
    pivots = true[:, :3, :3] @ PIVOT_LOCAL + true[:, :3, 3]
    wrong = np.stack([_turn_about_ray(T, p, np.radians(a)) for T, p, a in zip(true, pivots, (20, -25, 8, 0))])
    for T, Tw in zip(true, wrong):  # the pose is off in the image, its pivot is where it was
        assert np.allclose(project_rigid_np(Tw, PIVOT_LOCAL, K), project_rigid_np(T, PIVOT_LOCAL, K))
    masks = [_mask(T) for T in true]
    out, alignment = align_to_masks(_init(wrong), pivots, lambda i: masks[i], K)
    for T, To in zip(true, out.T_cam_shaft):
        assert _angle_deg(_model_direction(To, K), _model_direction(T, K)) < 1.0
        assert np.allclose(project_rigid_np(To, PIVOT_LOCAL, K), project_rigid_np(T, PIVOT_LOCAL, K), atol=1e-6)
    assert np.allclose(np.abs(alignment.turned_deg[:3]), [20, 25, 8], atol=1.0) and abs(alignment.turned_deg[3]) < 1.0
    assert alignment.to_dict()["frames"] == 4 and alignment.to_dict()["max_turn_deg"] == pytest.approx(25, abs=1)


def test_a_mask_with_too_little_shaft_or_none_leaves_the_pose():
    rng = np.random.default_rng(1)
    T = np.stack([_pose(rng) for _ in range(3)])
    pivots = T[:, :3, :3] @ PIVOT_LOCAL + T[:, :3, 3]
    wrong = np.stack([_turn_about_ray(t, p, np.radians(15)) for t, p in zip(T, pivots)])
    stub = _mask(T[0], shaft_m=0.012)  # the shaft barely out of the wrist's disc
    masks = [stub, np.zeros((512, 640), bool), None]
    out, alignment = align_to_masks(_init(wrong), pivots, lambda i: masks[i], K)
    assert np.array_equal(out.T_cam_shaft, wrong) and np.isnan(alignment.turned_deg).all()
    assert alignment.to_dict()["frames"] == 0 and "kept" in alignment.to_dict()["reason"]


def test_the_mask_direction_is_found_from_a_start_far_off_and_a_band_cut_by_the_border():
    T = _pose(np.random.default_rng(2))
    piv = project_rigid_np(T, PIVOT_LOCAL, K)
    true = _model_direction(T, K)
    px_per_m = K[0, 0] / T[2, 3]
    mask = _mask(T)
    mask[:, :40] = False  # the image border cuts the band obliquely
    for turn in (-35.0, 0.0, 30.0):
        c, s = np.cos(np.radians(turn)), np.sin(np.radians(turn))
        start = np.array([[c, -s], [s, c]]) @ true
        d = mask_shaft_direction(mask, piv, start, 0.015 * px_per_m, 0.008 * px_per_m)
        assert d is not None and _angle_deg(d, true) < 0.5, turn
    # a band far wider or narrower than a shaft at this depth is not taken for one
    assert mask_shaft_direction(mask, piv, true, 0.015 * px_per_m, 0.003 * px_per_m) is None
    assert mask_shaft_direction(mask, piv, true, 0.015 * px_per_m, 0.03 * px_per_m) is None
