"""Interchangeable keypoint pairs (tips 4/5, shaft dots 1/7, wrist dots 2/6): the assignment helper and the
initialisations that must give the same poses whatever a labeller calls each dot of a pair."""

from __future__ import annotations

import numpy as np
import torch

from surgcalib.calib.config import InitConfig
from surgcalib.calib.kinematic_init import kinematic_init
from surgcalib.calib.pairs import PAIRS, apply_order, pair_orders, resolve_pairs
from surgcalib.calib.pnp import pnp_init
from surgcalib.geometry.se3 import so3_exp

CFG = InitConfig()
DOT_PAIRS = ((0, 6), (1, 5))


def test_resolve_pairs_exchanges_a_pair_and_sends_a_single_label_to_the_nearer_point():
    proj = np.tile(np.arange(7, dtype=float)[:, None] * [10.0, 0.0], (3, 1, 1))
    kp = proj.copy()
    kp[0, [0, 6]] = kp[0, [6, 0]]  # frame 0: shaft dots exchanged
    kp[1, 6] = np.nan
    kp[1, 0] = proj[1, 6] + [0.5, 0.0]  # frame 1: one shaft dot, labelled id 1, lies on model dot 7
    have = np.isfinite(kp).all(-1)
    res = resolve_pairs(proj, kp, have)
    assert list(res.order[0]) == [6, 1, 2, 3, 4, 5, 0] and np.allclose(res.err[0], 0)
    assert res.order[1, 6] == 0 and np.isinf(res.err[1, 0]) and np.isclose(res.err[1, 6], 0.5)
    assert list(res.order[2]) == list(range(7))
    np.testing.assert_allclose(apply_order(kp, res.order)[0], proj[0])


def test_pair_orders_tries_both_ways_every_pair_with_a_label():
    have = np.array([True, False, True, True, True, False, False])  # dot 1 alone, wrist dots none, both tips
    orders = pair_orders(have)
    assert len(orders) == 4 and list(orders[0]) == list(range(7))
    assert {tuple(o[[0, 6]]) for o in orders} == {(0, 6), (6, 0)} and {tuple(o[[3, 4]]) for o in orders} == {(3, 4), (4, 3)}
    assert all(list(o[[1, 5]]) == [1, 5] for o in orders)
    assert len(pair_orders(np.ones(7, bool))) == 2 ** len(PAIRS)


def _relabelled(g, seed):
    """The twin's labels under two other conventions: (a) ids of each dot pair exchanged on random frames;
    (b) "facing": id 1 (2) is whichever dot of the pair is nearer the camera, the far one unlabelled."""
    rng = np.random.default_rng(seed)
    swapped = g.uv.copy()
    for a, b in DOT_PAIRS:
        sw = rng.random(len(g.uv)) < 0.5
        swapped[sw, a], swapped[sw, b] = g.uv[sw, b], g.uv[sw, a]
    facing = g.uv.copy()
    for a, b in DOT_PAIRS:
        far_a = g.kp[:, a, 2] > g.kp[:, b, 2]
        facing[far_a, a] = g.uv[far_a, b]
        facing[:, b] = np.nan
    return swapped, facing


def _scene(synth, n, seed):
    g = synth(n, seed)
    rng = np.random.default_rng(seed + 7)
    T_ref_rcm = np.eye(4)
    T_ref_rcm[:3, :3] = so3_exp(torch.tensor(rng.normal(0, 1.0, 3))).numpy()
    T_ref_rcm[:3, 3] = rng.normal(0, 0.2, 3)
    cp = T_ref_rcm @ g.psm.forward(torch.as_tensor(g.q), torch.as_tensor(g.jaw)).T_rcm_tip.numpy()
    return g, cp


def test_per_frame_pnp_gives_the_same_poses_under_other_dot_conventions(synth):
    g = synth(30, seed=3)
    ref = pnp_init(g.psm, g.q, g.jaw, g.uv, g.K, CFG)
    assert ref.ok.all()
    for uv in _relabelled(g, seed=1):
        init = pnp_init(g.psm, g.q, g.jaw, uv, g.K, CFG)
        assert init.ok.all()
        np.testing.assert_allclose(init.T_cam_shaft, ref.T_cam_shaft, atol=1e-5)
        assert np.nanmax(init.rms_px) < 1e-3


def test_kinematic_init_gives_the_same_poses_under_other_dot_conventions(synth):
    g, cp = _scene(synth, 40, seed=4)
    ref = kinematic_init(g.psm, cp, g.q, g.jaw, g.uv, g.K, CFG)
    np.testing.assert_allclose(ref.init.T_cam_shaft, g.T_cam_shaft, atol=1e-6)
    for uv in _relabelled(g, seed=2):
        res = kinematic_init(g.psm, cp, g.q, g.jaw, uv, g.K, CFG)
        assert res.init.ok.all() and res.refined.all()
        np.testing.assert_allclose(res.glob.T_cam_ref, ref.glob.T_cam_ref, atol=1e-6)
        np.testing.assert_allclose(res.init.T_cam_shaft, ref.init.T_cam_shaft, atol=1e-6)
        assert np.nanmax(res.init.rms_px) < 1e-3
