"""Units of the twin: rays, the ray caster (numba vs numpy reference), the error model, labels, CLI."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from surgcalib.data.synth.camera import ini_rig, ini_text, ray_grid, scale_K, surgpose_rig
from surgcalib.data.synth.errors import CHANNELS, sample_error_model
from surgcalib.data.synth.labels import LabelStyle, bbox, label_frame
from surgcalib.data.synth.lnd import instrument_solids
from surgcalib.data.synth.raycast import cast_grid, cast_grid_numpy, cast_rays, cast_rays_numpy
from surgcalib.errors import SurgcalibError


@pytest.fixture(scope="module")
def rig():
    return ini_rig(surgpose_rig((160, 128), np.random.default_rng(1)))


@pytest.mark.parametrize("side", ["left", "right"])
def test_rays_reproject_onto_their_pixels(rig, side: str) -> None:
    """Every pixel's ray, projected by cv2.projectPoints with the ini's distortion, lands on the pixel."""
    g = ray_grid(rig, side)
    K, dist, R, t = rig.view(side)
    H, W = g.xn.shape
    pts = (g.origin + 0.1 * g.dirs).reshape(-1, 3)  # in the left frame
    uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), cv2.Rodrigues(R)[0], t, K, dist)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    err = np.abs(uv.reshape(H, W, 2) - np.stack([u, v], -1))
    assert err.max() < 1e-6


def test_scale_K_follows_the_pixel_centre_rule() -> None:
    K = np.array([[1811.91, 0, 588.56], [0, 1809.64, 477.40], [0, 0, 1]])
    K2 = scale_K(K, 640 / 1400, 512 / 986)
    # the image's outer edges map onto each other: u = -0.5 -> -0.5 and u = W - 0.5 -> W' - 0.5
    for u, W, W2, f, c, f2, c2 in ((-0.5, 1400, 640, K[0, 0], K[0, 2], K2[0, 0], K2[0, 2]),
                                   (985.5, 986, 512, K[1, 1], K[1, 2], K2[1, 1], K2[1, 2])):
        x = (u - c) / f
        assert abs(f2 * x + c2 - ((u + 0.5) * W2 / W - 0.5)) < 1e-9


def test_ini_round_trip(rig) -> None:
    again = ini_rig(rig)
    for a in ("K_left", "K_right", "dist_left", "dist_right", "R", "T"):
        np.testing.assert_allclose(getattr(again, a), getattr(rig, a), atol=1e-9)
    assert "R_8" in ini_text(rig) and "T_2" in ini_text(rig)


def _scene_solids(seed: int):
    """A random instrument pose in front of the camera: (solid, T) list."""
    rng = np.random.default_rng(seed)
    from surgcalib.geometry.se3 import make_T, so3_exp

    T_shaft = make_T(so3_exp(rng.normal(size=3)), np.array([0.0, 0.0, 0.09]) + rng.normal(0, 0.01, 3))
    parts = np.stack([T_shaft, T_shaft @ make_T(so3_exp(rng.normal(size=3) * 0.5), np.zeros(3)),
                      T_shaft @ make_T(so3_exp(np.array([0.3, 0, 0])), np.array([0.009, 0, 0])),
                      T_shaft @ make_T(so3_exp(np.array([-0.3, 0, 0])), np.array([0.009, 0, 0]))])
    return [(s, T) for s, T, _ in instrument_solids(parts, 0.08)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numba_caster_matches_the_numpy_reference(rig, seed: int) -> None:
    solids = _scene_solids(seed)
    g = ray_grid(rig, "left")
    a, b = cast_grid(solids, g), cast_grid_numpy(solids, g)
    assert (a.solid >= 0).sum() > 50
    np.testing.assert_array_equal(a.solid, b.solid)
    hit = a.solid >= 0
    np.testing.assert_allclose(a.depth[hit], b.depth[hit], rtol=1e-10)
    np.testing.assert_allclose(a.normal[hit], b.normal[hit], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(a.normal[hit], axis=1), 1.0, atol=1e-9)
    dirs = g.dirs.reshape(-1, 3)[::7]
    t1, s1 = cast_rays(solids, g.origin, dirs)
    t2, s2 = cast_rays_numpy(solids, g.origin, dirs)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_allclose(t1[s1 >= 0], t2[s2 >= 0], rtol=1e-10)


def test_shaft_silhouette_has_the_right_width(rig) -> None:
    """An 8 mm shaft across the view at 100 mm depth is 8 mm * f / z pixels wide (here near the centre)."""
    from surgcalib.data.synth.lnd import shaft_tube
    from surgcalib.geometry.se3 import make_T, so3_exp

    T = make_T(so3_exp(np.array([0.0, np.pi / 2, 0.0])), np.array([0.04, 0.0, 0.1]))  # shaft z along camera +x
    g = ray_grid(rig, "left")
    buf = cast_grid([(shaft_tube(0.1), T)], g)
    col = int(round(rig.K_left[0, 2]))
    rows = np.flatnonzero(buf.solid[:, col] >= 0)
    expected = 0.008 * rig.K_left[1, 1] / 0.1
    assert abs(len(rows) - expected) <= 2.0
    mid = rows[len(rows) // 2]
    assert abs(buf.depth[mid, col] - 0.096) < 0.5e-3  # front surface: 100 mm - radius


def test_error_model_magnitudes_and_backlash_direction() -> None:
    rng = np.random.default_rng(0)
    none = sample_error_model("none", rng)
    t = np.linspace(0, 4 * np.pi, 400)
    q = np.stack([0.2 * np.sin(t), 0.1 * np.cos(t), 0.12 + 0.02 * np.sin(t), np.sin(t), 0.5 * np.sin(t),
                  0.4 * np.cos(t)], 1)
    jaw = 0.5 + 0.4 * np.sin(t)
    qr, jr = none.apply(q, jaw, rng)
    np.testing.assert_array_equal(qr, q)
    np.testing.assert_array_equal(jr, jaw)
    for _ in range(20):
        m = sample_error_model("realistic", rng)
        deg = np.degrees(np.abs(m.offset))
        assert (1.0 <= deg[:2]).all() and (deg[:2] <= 3.0).all()
        assert 0.002 <= abs(m.offset[2]) <= 0.006
        assert (np.degrees(m.backlash[3:]) >= 1.0).all() and (np.degrees(m.backlash[3:]) <= 5.0).all()
        assert (np.degrees(m.field[:, 0]) >= 0.3).all() and (np.degrees(m.field[:, 0]) <= 0.7).all()
        s = sample_error_model("severe", rng)
        assert np.degrees(np.abs(s.offset[:2])).min() >= 2.0
    # backlash alone: the error has one sign while the joint rises and the other while it falls
    from dataclasses import replace

    b = replace(none, backlash=np.full(7, np.radians(3.0)))
    qr, jr = b.apply(q, jaw, rng)
    e = qr[:, 3] - q[:, 3]
    v = np.gradient(q[:, 3])
    steady = (np.abs(v) > 0.5 * np.abs(v).max()) & (t > np.pi)  # after the start-up transient
    assert np.all(np.sign(e[steady & (v > 0)]) == np.sign(e[steady & (v > 0)][0]))
    assert np.allclose(np.abs(e[steady]), np.radians(1.5), atol=1e-9)
    assert np.sign(e[steady & (v > 0)][0]) != np.sign(e[steady & (v < 0)][0])
    assert len(CHANNELS) == 7


def test_labels_noise_rounding_swaps_and_nulls() -> None:
    rng = np.random.default_rng(0)
    uv = np.array([[50.3, 40.2], [60.0, 41.0], [70.0, 42.0], [80.0, 43.0], [85.0, 50.0], [61.0, 30.0], [49.0, 30.0]])
    vis = np.array([True, True, False, True, True, True, True])
    style = LabelStyle()
    swaps, errs = 0, []
    for n in range(1, 2001):
        lab = label_frame({"PSM3": uv.copy()}, {"PSM3": vis.copy()}, (128, 96), n, style, rng)
        assert lab.points[10] is None  # occluded pivot dot (id 3 + 7)
        assert set(lab.points) >= {8, 9, 10, 11, 12} and set(lab.points) <= set(range(8, 15))
        p = np.array(lab.points[8])
        assert (p == np.round(p)).all()
        errs.append(p - uv[0])
        swaps += "PSM3" in lab.swapped
    assert 0.03 < swaps / 2000 < 0.07
    sd = np.std(np.array(errs), axis=0)
    assert (np.abs(sd - np.sqrt(0.7**2 + 1 / 12)) < 0.1).all()
    first = [np.array(label_frame({"PSM1": uv}, {"PSM1": vis}, (128, 96), 0, style, rng).points[1]) - uv[0]
             for _ in range(300)]
    assert np.std(first) > 2.0  # the first frame is labelled more loosely
    out = label_frame({"PSM1": uv + [100.0, 0.0]}, {"PSM1": vis}, (128, 96), 5, style, rng)
    assert out.points[1] is None  # out of the image


def test_bbox() -> None:
    m = np.zeros((10, 12), np.uint8)
    m[2:5, 3:9] = 3
    assert bbox(m, 3) == [3, 2, 6, 3]
    assert bbox(m, 1) is None


def test_cli_writes_a_recording_and_rejects_bad_options(tmp_path) -> None:
    from typer.testing import CliRunner

    from surgcalib.cli import load_commands

    app = load_commands()
    r = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "out"), "--videos", "0-1", "--n-frames", "2", "--size",
                                 "96x80", "--noise", "severe", "--seed", "4"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "out" / "000001" / "regular" / "right_video.mp4").is_file()
    r = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "bad"), "--n-frames", "2", "--noise", "huge"])
    assert r.exit_code == 2 and "noise" in r.output


def test_jittered_dots_move_the_painted_dots_but_not_the_tips() -> None:
    from surgcalib.data.synth.writer import make_session, simulate_video

    exact = make_session(5, (96, 80), noise="none")
    jit = make_session(5, (96, 80), noise="none", dots="jittered")
    a, b = simulate_video(exact, 0, 6), simulate_video(jit, 0, 6)
    for arm in ("PSM1", "PSM3"):
        np.testing.assert_array_equal(a[arm].q, b[arm].q)  # same motion
        d = np.linalg.norm(a[arm].keypoints - b[arm].keypoints, axis=-1)  # [N, 7]
        assert np.all(d[:, 3:5] == 0.0)  # tips are fixed by the jaws' geometry
        assert np.all(d[:, [0, 1, 6]] > 1e-6) and np.all(d < 3e-3)
        # the shaft dots stay on the 4 mm shaft surface
        T = b[arm].parts[:, 0]
        local = np.einsum("nji,nj->ni", T[:, :3, :3], b[arm].keypoints[:, 0] - T[:, :3, 3])
        np.testing.assert_allclose(np.hypot(local[:, 0], local[:, 1]), 0.004, atol=1e-9)


def test_uv_markers_leave_the_instrument_unmarked_and_change_nothing_else() -> None:
    from surgcalib.data.synth.scene import ArmState
    from surgcalib.data.synth.writer import make_session, simulate_video

    vis = make_session(3, (320, 256), noise="none", markers="visible")
    uv = make_session(3, (320, 256), noise="none")  # the default: SurgPose's white-light look
    a, b = simulate_video(vis, 0, 3), simulate_video(uv, 0, 3)
    near = np.zeros((256, 320), bool)
    states = []
    for arm in ("PSM1", "PSM3"):
        np.testing.assert_array_equal(a[arm].keypoints, b[arm].keypoints)  # same motion and labels
        t = a[arm]
        states.append(ArmState(label=vis.arms[arm].label, parts=t.parts[1], keypoints=t.keypoints[1],
                               shaft_length=float(t.shaft_len[1])))
        for u, v in vis.rig.project(t.keypoints[1], "left"):
            if np.isfinite([u, v]).all():
                cv2.circle(near.view(np.uint8), (int(round(u)), int(round(v))), 12, 1, -1)
    dotted, plain = vis.scene.render(states, "left"), uv.scene.render(states, "left")
    np.testing.assert_array_equal(dotted.mask, plain.mask)
    diff = np.abs(dotted.radiance - plain.radiance).max(axis=-1)
    assert np.all(diff[~near] == 0.0)  # only the dots differ...
    assert (diff > 0.01).sum() > 20  # ...and the visible twin does paint them
    with pytest.raises(SurgcalibError, match="markers"):
        make_session(3, (96, 80), markers="painted")
