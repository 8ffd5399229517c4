"""Step 1: EPnP + RANSAC recovers a known shaft pose from projected model keypoints."""

from __future__ import annotations

import numpy as np
import pytest

from surgcalib.calib.config import InitConfig
from surgcalib.calib.pnp import paper_joints, pnp_init
from surgcalib.errors import ShapeError


def _rot_err_deg(A, B):
    c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def test_pnp_recovers_known_pose_with_noise_swaps_and_missing(synth):
    g = synth(40, seed=1)
    psm, q, jaw, T_true, uv, K_TEST = g.psm, g.q, g.jaw, g.T_cam_shaft, g.uv, g.K
    rng = np.random.default_rng(0)
    uv = uv + rng.normal(0, 0.3, uv.shape)
    uv[5:10, [3, 4]] = uv[5:10, [4, 3]]  # swapped tip labels
    uv[::7, 5:] = np.nan  # second dots missing on some frames
    uv[3, :4] = np.nan  # too few points: must fail, counted
    init = pnp_init(psm, q, jaw, uv, K_TEST, InitConfig())
    assert not init.ok[3] and init.failures.get("too few keypoints") == 1
    ok = np.flatnonzero(init.ok)
    assert len(ok) >= 36
    assert init.swapped[5:10].all() and not init.swapped[10:20].any()
    t_err = np.linalg.norm(init.T_cam_shaft[ok, :3, 3] - T_true[ok, :3, 3], axis=1)
    r_err = np.array([_rot_err_deg(init.T_cam_shaft[i], T_true[i]) for i in ok])
    assert np.median(t_err) < 2e-3 and np.median(r_err) < 3.0


def test_pnp_exact_keypoints_are_recovered_exactly(synth):
    g = synth(10, seed=2)
    psm, q, jaw, T_true, uv, K_TEST = g.psm, g.q, g.jaw, g.T_cam_shaft, g.uv, g.K
    init = pnp_init(psm, q, jaw, uv, K_TEST, InitConfig())
    assert init.ok.all()
    np.testing.assert_allclose(init.T_cam_shaft, T_true, atol=1e-5)
    assert np.nanmax(init.rms_px) < 1e-3


def test_paper_joints_mapping_and_shape_error():
    q = np.zeros((2, 6))
    q[:, 4], q[:, 5] = 0.3, -0.2
    a, tl, tr = paper_joints(q, np.array([0.4, -0.1]))
    np.testing.assert_allclose(a, 0.3)
    np.testing.assert_allclose(tl, [0.0, -0.2])  # negative jaw clamps to closed
    np.testing.assert_allclose(tr, [-0.4, -0.2])
    with pytest.raises(ShapeError, match=r"\[N, 6\]"):
        paper_joints(np.zeros((3, 5)), None)
