"""The kinematic tip prior: predicted tips from a calibration, and the refiner's choice of peaks with them."""

from __future__ import annotations

import dataclasses
import itertools
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from perception_helpers import TINY_REFINER, DrawnRecording, PeakRefiner, constant_model
from scipy.ndimage import maximum_filter

from surgcalib.data import load_recording
from surgcalib.data.calibration_file import Calibration
from surgcalib.errors import ConfigError
from surgcalib.perception import detect as detect_module
from surgcalib.perception import detector as detector_module
from surgcalib.perception.detect import Detector, detect_recording, redetect_recording
from surgcalib.perception.io import read_keypoints_yaml
from surgcalib.perception.layout import TIP_SLOTS
from surgcalib.perception.model import ModelFile
from surgcalib.perception.prior import (
    ALIGN_MIN_FRAMES,
    PLACED_PROBABILITY,
    PRIOR_MAX_CANDIDATES,
    PRIOR_MIN_PROBABILITY,
    PriorConfig,
    TipPeaks,
    align_prior,
    apply_prior,
    choose_tips,
    kinematic_tips,
    peak_candidates,
    prior_agrees,
)
from surgcalib.perception.refine import refine_frame_tips, refine_tips
from surgcalib.perception.window import apply_affine, invert_affine, window_affine
from surgcalib.perception.tipnet import TipRefinerConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
from tiny_surgpose import labels, make_scene, write_folder  # noqa: E402

SMALL = TipRefinerConfig(crop_size=32, zoom=2.0, widths=(8, 8, 8, 12, 12), decoder_width=8)


def test_kinematic_tips_are_the_calibrated_tips_projected_with_the_recordings_camera(tmp_path):
    """Against the tiny folder's labels (its own OpenCV projection of T_cam_base · cp · tips(jaw)), with
    a lag (the last frames have no kinematics) and an arm the calibration lacks."""
    scene = make_scene(n=8)
    write_folder(tmp_path, scene, lag=2)
    rec = load_recording(tmp_path, 0, size=None, lag=2)
    lab = labels(scene, "left", 8, lag=2)
    got = kinematic_tips(rec, {"PSM1": scene.T_cam_base["PSM1"]})
    assert got.shape == (8, 2, 2, 2)
    for n in range(8):
        if n + 2 < scene.n:
            np.testing.assert_allclose(got[n, 0], [lab[n][4], lab[n][5]], atol=1e-6)
        else:
            assert np.isnan(got[n]).all()
    assert np.isnan(got[:, 1]).all()


def _brute_force(prob, off, prior, cfg):
    """The best pair by explicit loops: both tips from the 3x3 local maxima (scipy's filter) of at least
    the minimum probability, the strongest eight, or one of them placed from the other; one peak for both
    split either side of it where the predicted tips are within the merge distance."""
    peak = (prob == maximum_filter(prob, size=3, mode="constant", cval=-np.inf)) & (prob >= PRIOR_MIN_PROBABILITY)
    cands = sorted(((prob[y, x], np.array([x + off[0, y, x], y + off[1, y, x]])) for y, x in zip(*np.nonzero(peak))),
                   key=lambda c: -c[0])[:8]
    q = np.asarray(prior)
    dq = q[1] - q[0]
    options = [(a[1], b[1], np.log(a[0]) + np.log(b[0]), a[0], b[0], i == j)
               for (i, a), (j, b) in itertools.product(enumerate(cands), repeat=2)]
    if cfg.place:
        options += [(c, c + dq, np.log(p) + np.log(PLACED_PROBABILITY), p, p, False) for p, c in cands]
        options += [(c - dq, c, np.log(p) + np.log(PLACED_PROBABILITY), p, p, False) for p, c in cands]
    best, arg = -np.inf, None
    for t1, t2, lp, p1, p2, same in options:
        fit = np.sum((t2 - t1 - dq) ** 2) / (2 * cfg.sigma_rel ** 2)
        s = lp - np.sum(((t1 + t2) / 2 - q.mean(0)) ** 2) / (2 * cfg.sigma ** 2) - fit
        if s > best and same and np.hypot(*dq) <= cfg.merge:
            best, arg = s, (np.stack([t1 - dq / 2, t2 + dq / 2]), np.array([p1, p2]))
        elif s > best:
            g = np.exp(-fit)
            best, arg = s, (np.stack([t1, t2]), np.array([max(p1, p2 * g), max(p2, p1 * g)]))
    return arg


@pytest.mark.parametrize("seed", range(6))
def test_choose_tips_is_the_best_pair_of_peaks(seed):
    rng = np.random.default_rng(seed)
    prob = rng.uniform(0, 0.3, (24, 24)) ** 2
    for _ in range(4):
        prob[rng.integers(2, 22), rng.integers(2, 22)] = rng.uniform(0.05, 1.0)
    off = rng.uniform(-1, 1, (2, 24, 24))
    peaks = torch.nn.functional.max_pool2d(torch.from_numpy(prob)[None, None], 3, 1, 1)[0, 0].numpy() == prob
    prior = rng.uniform(0, 24, (2, 2))
    cfg = PriorConfig(sigma=4.0, sigma_rel=2.0, place=bool(seed % 2), merge=(0.0, 6.0, 40.0)[seed % 3])
    uv, p = choose_tips(peak_candidates(prob, peaks, off), prior, cfg)
    euv, ep = _brute_force(prob, off, prior, cfg)
    np.testing.assert_allclose(uv, euv, atol=1e-12)
    np.testing.assert_allclose(p, ep, atol=1e-12)


def _choose(prob, peaks, off, prior, cfg):
    return choose_tips(peak_candidates(prob, peaks, off), prior, cfg)


def test_peak_candidates_are_the_strongest_peaks_with_their_offsets_then_nan():
    prob = np.zeros((16, 16))
    prob[3, 4], prob[10, 12], prob[8, 2], prob[1, 1] = 0.5, 0.9, PRIOR_MIN_PROBABILITY, PRIOR_MIN_PROBABILITY / 2
    off = np.zeros((2, 16, 16))
    off[:, 10, 12] = 0.25, -0.5
    got = peak_candidates(prob, prob > 0, off)
    assert got.shape == (PRIOR_MAX_CANDIDATES, 3)
    np.testing.assert_allclose(got[:3], [[12.25, 9.5, 0.9], [4, 3, 0.5], [2, 8, PRIOR_MIN_PROBABILITY]])
    assert np.isnan(got[3:]).all()
    many = np.linspace(0.1, 0.9, 64).reshape(8, 8)
    got = peak_candidates(many, np.ones((8, 8), bool), np.zeros((2, 8, 8)))
    np.testing.assert_allclose(got[:, 2], many.ravel()[::-1][:PRIOR_MAX_CANDIDATES])
    assert choose_tips(np.full((PRIOR_MAX_CANDIDATES, 3), np.nan), np.zeros((2, 2)), PriorConfig()) is None


def test_choose_tips_takes_a_weak_peak_at_a_predicted_tip_one_peak_for_closed_jaws_or_places_a_tip():
    prob = np.zeros((32, 32))
    prob[10, 8], prob[10, 24] = 0.9, 0.08  # strong peak (8, 10), weak (24, 10)
    peaks, off = prob > 0, np.zeros((2, 32, 32))
    cfg = PriorConfig(sigma=4.0, sigma_rel=2.0)
    uv, p = _choose(prob, peaks, off, np.array([[9.0, 11.0], [25.0, 11.0]]), cfg)  # both 1.4 px off
    np.testing.assert_allclose(uv, [[8, 10], [24, 10]])
    np.testing.assert_allclose(p, [0.9, 0.9])  # the weak peak is just where the strong one and the vector say
    uv, p = _choose(prob, peaks, off, np.array([[9.0, 11.0], [26.0, 11.0]]), cfg)  # the vector 1 px off
    np.testing.assert_allclose(uv, [[8, 10], [24, 10]])
    np.testing.assert_allclose(p, [0.9, 0.9 * np.exp(-1 / 8)])
    uv, _ = _choose(prob, peaks, off, np.array([[25.0, 11.0], [9.0, 11.0]]), cfg)  # the prior's order
    np.testing.assert_allclose(uv, [[24, 10], [8, 10]])
    # closed jaws, one peak for both: the tips merged into it, so they are put either side of it
    uv, p = _choose(prob, peaks, off, np.array([[9.0, 10.0], [11.0, 10.0]]), cfg)
    np.testing.assert_allclose(uv, [[7, 10], [9, 10]])
    np.testing.assert_allclose(p, [0.9, 0.9])
    uv, _ = _choose(prob, peaks, off, np.array([[9.0, 10.0], [11.0, 10.0]]), dataclasses.replace(cfg, merge=1.9))
    np.testing.assert_allclose(uv, [[8, 10], [8, 10]])  # predicted farther apart than merge: both at the peak
    # the second jaw has no peak: its tip is placed at the first plus the predicted tip-to-tip vector,
    # with the first one's confidence; without placing, the nearest peak is taken
    prior = np.array([[10.0, 12.0], [10.0, 24.0]])  # both predicted tips 2 px off, as one
    uv, p = _choose(prob, peaks, off, prior, cfg)
    np.testing.assert_allclose(uv, [[8, 10], [8, 22]])
    np.testing.assert_allclose(p, [0.9, 0.9])
    uv, _ = _choose(prob, peaks, off, prior, dataclasses.replace(cfg, place=False, merge=0.0))
    np.testing.assert_allclose(uv, [[8, 10], [8, 10]])
    assert _choose(prob * 0.01, peaks, off, np.zeros((2, 2)), cfg) is None  # nothing above the minimum


def test_prior_config_checks_and_scales_its_distances():
    assert PriorConfig(10.0, 4.0, gate=30.0, merge=8.0).for_width(320) == PriorConfig(5.0, 2.0, gate=15.0, merge=4.0)
    for bad in ({"sigma": 0.0}, {"sigma_rel": -1.0}, {"gate": 0.0}):
        with pytest.raises(ConfigError, match="sigmas and gate must be > 0"):
            PriorConfig(**bad)
    with pytest.raises(ConfigError, match="merge distance must be >= 0 px, got -1"):
        PriorConfig(merge=-1.0)


def test_prior_agrees_where_one_own_tip_is_near_a_predicted_one():
    cfg = PriorConfig(gate=5.0)
    prior = np.array([[10.0, 10.0], [30.0, 10.0]])
    assert prior_agrees(np.array([[12.0, 13.0], [12.0, 13.0]]), prior, cfg)  # both on the first jaw
    assert prior_agrees(np.array([[50.0, 50.0], [33.0, 14.0]]), prior, cfg)
    assert not prior_agrees(np.array([[16.0, 10.0], [24.0, 10.0]]), prior, cfg)  # 6 px from both


def test_the_refiner_keeps_its_peaks_and_a_prior_chooses_among_them():
    """One strong and one weak refiner peak (below second_peak): alone both tips are the strong one, and
    both peaks are kept (frame px); with a prior at the weak one, it is the second tip; an arm whose
    prior is NaN, or whose own tips are far from it (the gate), keeps the refiner's tips."""
    img = np.zeros((70, 90, 3), np.uint8)
    masks = np.zeros((2, 35, 45))
    main = np.array([[[30.0, 20.0], [46.0, 20.0]], [[30.0, 20.0], [46.0, 20.0]]])
    A = window_affine(main[0].mean(0), 1.0, 0.0, 32)
    back = lambda q: apply_affine(invert_affine(A), np.array(q, float))  # noqa: E731
    net = PeakRefiner([(8, 16), (22, 18)], SMALL, logits=(3.0, -2.0))
    uv, conf, seen = refine_tips(net, img, main, 1.0, masks)
    np.testing.assert_allclose(uv, [[back((8, 16))] * 2] * 2, atol=1e-6)
    weak, strong = torch.sigmoid(torch.tensor([-2.0, 3.0])).numpy()
    np.testing.assert_allclose(seen.own, uv)
    for a in range(2):
        np.testing.assert_allclose(seen.candidates[a, :2], [[*back((8, 16)), strong], [*back((22, 18)), weak]], atol=1e-6)
        assert np.isnan(seen.candidates[a, 2:]).all()
    prior = np.stack([back([[21.0, 17.0], [9.0, 15.0]]), np.full((2, 2), np.nan)])
    peaks = TipPeaks(seen.own[None], seen.candidates[None])
    got, got_conf, used = apply_prior(uv[None], conf[None], peaks, prior[None], PriorConfig(3.0, 3.0, place=False))
    np.testing.assert_allclose(got[0, 0], back([(22, 18), (8, 16)]), atol=1e-6)
    np.testing.assert_allclose(got_conf[0, 0], [max(weak, strong * np.exp(-4 / 18)), strong], atol=1e-6)  # vector 2 px off
    np.testing.assert_array_equal(got[0, 1], uv[1])
    np.testing.assert_array_equal(used, [[True, False]])
    far = prior + np.array([[[40.0, 0.0]], [[0.0, 0.0]]])  # the refiner's tips are 28+ px from both
    got, _, used = apply_prior(uv[None], conf[None], peaks, far[None], PriorConfig(3.0, 3.0, False, gate=20.0))
    np.testing.assert_array_equal(got[0], uv)
    assert not used.any()
    # on a frame twice the refiner's frame size, the peaks come back in that frame's pixels
    _, _, big = refine_frame_tips(net, np.zeros((140, 180, 3), np.uint8), 2 * main + 0.5, (45, 35), masks)
    np.testing.assert_allclose(big.candidates[..., :2], 2 * seen.candidates[..., :2] + 0.5, atol=1e-6)
    np.testing.assert_allclose(big.own, 2 * seen.own + 0.5, atol=1e-6)


def _tips_model() -> ModelFile:
    bias = [0.0] * 8
    bias[3], bias[7] = 2.0, 2.0  # both arms in view
    main = constant_model(bias)
    return ModelFile(main.model, main.config,
                     refiner=PeakRefiner([(5, 5), (20, 9)], TINY_REFINER, logits=(3.0, -2.0)).eval())


def test_detect_with_a_calibration_chooses_the_tips_from_the_kept_peaks_in_one_run(tmp_path, monkeypatch):
    """The refiner runs once per frame; PSM1's tips (calibrated) become the weak and the strong peak in
    the prior's order, PSM3's (not calibrated) stay as without the calibration."""
    rec = DrawnRecording(n_frames=3, size=(96, 80))
    rec.cp = {"PSM1": None, "PSM3": None}
    det = Detector(_tips_model(), mirror_tips=False)
    plain = list(det.run(rec.iter_frames(), batch_size=2))
    (strong, weak), p = plain[0].peaks.candidates[0, :2, :2], plain[0].peaks.candidates[0, :2, 2]
    np.testing.assert_allclose(p, torch.sigmoid(torch.tensor([3.0, -2.0])).numpy(), rtol=1e-6)
    prior = np.full((3, 2, 2, 2), np.nan)  # PSM3 not calibrated
    prior[:, 0] = [weak + 1.0, strong + 1.0]  # the midpoint 1.4 px off, the vector exact
    asked, calls = [], []
    monkeypatch.setattr(detect_module, "kinematic_tips", lambda r, T, arms: asked.append(sorted(T)) or prior)
    real = detector_module.refine_frame_tips
    monkeypatch.setattr(detector_module, "refine_frame_tips", lambda *a, **k: calls.append(1) or real(*a, **k))
    trusted, real_apply = [], detect_module.apply_prior
    monkeypatch.setattr(detect_module, "apply_prior", lambda *a: trusted.append(a[-1]) or real_apply(*a))
    cal = Calibration.from_transforms({"PSM1": np.eye(4)})
    trust = PriorConfig(sigma=7.0, sigma_rel=2.0)
    res = detect_recording(det, rec, tmp_path / "d", calibration=cal, prior=trust, progress=False, threshold=0.01)
    assert asked == [["PSM1"]] and len(calls) == 3
    assert trusted == [trust.for_width(96)]  # the distances are of a 640-px-wide image: scaled to the frames
    kp = read_keypoints_yaml(res.keypoints_path, 3)
    for n in range(3):
        np.testing.assert_allclose(kp[n, [3, 4]], [weak, strong], atol=0.01)  # ids 4, 5
        np.testing.assert_allclose(kp[n, [10, 11]], plain[n].uv[TIP_SLOTS[1]], atol=0.01)  # ids 11, 12
    info = json.loads((res.out_dir / "detect.json").read_text())["tip_prior"]
    assert info.pop("prior_s") >= 0
    assert info == {"calibration": "", "arms": ["PSM1"], "sigma": 7.0, "sigma_rel": 2.0, "place": True,
                    "gate": PriorConfig.gate, "merge": PriorConfig.merge, "px_scale": 96 / 640,
                    "shift_px": {"PSM1": [0.0, 0.0]}, "chosen": {"PSM1": 1.0}}
    plain_dir = detect_recording(det, rec, tmp_path / "e", progress=False).out_dir
    assert json.loads((plain_dir / "detect.json").read_text())["tip_prior"] is None
    # the same choice from the plain run's own output, without the network
    again = redetect_recording(rec, plain_dir, tmp_path / "f", calibration=cal, prior=trust, threshold=0.01)
    assert len(calls) == 6 and again.keypoints_path.read_text() == res.keypoints_path.read_text()


def test_align_prior_is_the_median_shift_of_the_nearest_tips():
    rng = np.random.default_rng(0)
    n = 30
    tips = rng.uniform(50, 400, (n, 2, 2, 2))
    conf = np.full((n, 2, 2), 0.9)
    prior = tips[:, :, ::-1] - np.array([7.0, -4.0]) + rng.normal(0, 0.5, tips.shape)  # swapped order, shifted
    prior[:, 1] = tips[:, 1]  # arm 2: no shift
    prior[:5, 0] += 80.0  # a few frames far off do not move a median
    conf[5:9, 0, 1] = 0.1  # nor do frames with a tip below the threshold count
    shift = align_prior(prior, tips, conf, 0.3)
    np.testing.assert_allclose(shift[0], [7.0, -4.0], atol=0.5)
    np.testing.assert_allclose(shift[1], [0.0, 0.0], atol=1e-12)
    few = conf.copy()
    few[ALIGN_MIN_FRAMES - 1:, 0] = 0.0
    assert (align_prior(prior, tips, few, 0.3)[0] == 0).all()  # too few frames: no shift


def test_detect_with_a_calibration_says_what_is_missing(tmp_path):
    rec = DrawnRecording(n_frames=1)
    rec.cp = {"PSM1": None, "PSM3": None}
    with pytest.raises(ConfigError, match="has none"):
        detect_recording(Detector(_tips_model(), refine=False), rec, tmp_path / "d",
                         calibration=Calibration.from_transforms({"PSM1": np.eye(4)}), model_path="m.pt")
    with pytest.raises(ConfigError, match="calibrates none of this recording's arms"):
        detect_recording(Detector(_tips_model()), rec, tmp_path / "d",
                         calibration=Calibration.from_transforms({"PSM2": np.eye(4)}))
    detect_recording(Detector(_tips_model(), refine=False), rec, tmp_path / "plain", progress=False)
    with pytest.raises(ConfigError, match="plain/detections.npz: detected by a model without a tip refiner"):
        redetect_recording(rec, tmp_path / "plain", tmp_path / "d",
                           calibration=Calibration.from_transforms({"PSM1": np.eye(4)}))
