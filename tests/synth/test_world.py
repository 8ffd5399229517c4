"""World variation of the twin: each axis has its effect, worlds are reproducible, ``none`` is the twin."""

from __future__ import annotations

import configparser
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from surgcalib.data.synth import write_twin
from surgcalib.data.synth.errors import sample_error_model
from surgcalib.data.synth.labels import LabelStyle, label_frame
from surgcalib.data.synth.lnd import DEFAULT_GEOMETRY, LNDGeometry
from surgcalib.data.synth.scene import ArmState, finish
from surgcalib.data.synth.world import (AXES, AppearanceAxis, CameraAxis, ConventionsAxis, KinematicsAxis, LagAxis,
                                        MotionAxis, World, imperfections, load_world, sample_world)
from surgcalib.data.synth.writer import make_session, simulate_video, write_video
from surgcalib.errors import ConfigError, SurgcalibError

SIZE = (96, 80)
ARMS = ("PSM1", "PSM3")


def _draw(level: str, axes="all", seed: int = 0) -> World:
    return sample_world(level, axes, np.random.default_rng(np.random.SeedSequence([seed, 7])))


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _states(session, truth, n: int) -> list[ArmState]:
    return [ArmState(label=session.arms[a].label, parts=truth[a].parts[n], keypoints=truth[a].keypoints[n],
                     shaft_length=float(truth[a].shaft_len[n]), geometry=session.world.geometry) for a in session.arms]


def test_worlds_are_reproducible_and_each_axis_draws_alone_what_it_draws_with_the_others() -> None:
    assert _draw("severe", seed=3) == _draw("severe", seed=3)
    assert _draw("severe", seed=3) != _draw("severe", seed=4)
    assert _draw("none") == World()
    full = _draw("realistic", seed=2)
    for axis in AXES:
        alone = _draw("realistic", [axis], seed=2)
        assert getattr(alone, axis) == getattr(full, axis) != getattr(World(), axis)
        assert all(getattr(alone, a) == getattr(World(), a) for a in AXES if a != axis)
    with pytest.raises(SurgcalibError, match="vary level"):
        _draw("extreme")
    with pytest.raises(SurgcalibError, match="axes"):
        _draw("low", ["geometry", "colour"])


def test_vary_none_and_the_default_world_write_todays_twin(tmp_path: Path) -> None:
    kw = dict(frames=3, size=SIZE, seed=1, progress=False)
    base = _files(write_twin(tmp_path / "base", **kw)[0])
    for name, extra in (("none", dict(vary="none", vary_axes="geometry")), ("world", dict(world=World()))):
        assert _files(write_twin(tmp_path / name, **kw, **extra)[0]) == base
    assert "world" not in json.loads(base["ground_truth.json"])
    # an axis varied alone leaves every other stream as it was: the labeller's world moves labels only
    lab = _files(write_twin(tmp_path / "labels", **kw, vary="severe", vary_axes="labels")[0])
    assert lab["keypoints_left.yaml"] != base["keypoints_left.yaml"]
    for name in ("api_jp_data.yaml", "api_cp_data.yaml", "masks_left/frame1.png", "StereoCalibrationDVRK.ini"):
        assert lab[name] == base[name]
    gt = json.loads(lab["ground_truth.json"])
    assert gt["world"] == _draw("severe", ["labels"], seed=1).to_dict()


def test_geometry_moves_the_silhouette_and_puts_the_keypoints_on_the_varied_surfaces() -> None:
    big = LNDGeometry(**{k: getattr(DEFAULT_GEOMETRY, k) * 1.2 for k in (
        "shaft_radius", "clevis_radius", "wrist_radius", "wrist_half_width", "wrist_half_height", "jaw_length",
        "jaw_width")}, shaft_dot_z=(-0.010, -0.008), wrist_dot_x=(0.0055, 0.0035))
    plain = make_session(2, (160, 128), noise="none")
    varied = make_session(2, (160, 128), noise="none", world=World(geometry=big))
    a, b = simulate_video(plain, 0, 2), simulate_video(varied, 0, 2)
    for arm in ARMS:
        np.testing.assert_array_equal(a[arm].q, b[arm].q)  # the same motion, another instrument
        t = b[arm]
        for tip, part in ((3, 2), (4, 3)):  # the tips at the longer jaws' ends
            np.testing.assert_allclose(np.linalg.norm(t.keypoints[:, tip] - t.parts[:, part, :3, 3], axis=1),
                                       big.jaw_length, atol=1e-12)
        shaft = np.einsum("nji,nj->ni", t.parts[:, 0, :3, :3], t.keypoints[:, 0] - t.parts[:, 0, :3, 3])
        np.testing.assert_allclose(shaft, np.tile([big.shaft_radius, 0.0, -0.010], (2, 1)), atol=1e-12)
        wrist = np.einsum("nji,nj->ni", t.parts[:, 1, :3, :3], t.keypoints[:, 5] - t.parts[:, 1, :3, 3])
        np.testing.assert_allclose(wrist, np.tile([0.0035, -big.wrist_half_width, 0.0], (2, 1)), atol=1e-12)
    m0 = plain.scene.render(_states(plain, a, 1), "left").mask
    m1 = varied.scene.render(_states(varied, b, 1), "left").mask
    assert (m0 > 0).sum() > 100 and (m1 > 0).sum() > 1.15 * (m0 > 0).sum()


def _labelled(session, frames: int, out: Path) -> tuple[dict, dict]:
    folder = write_video(session, out, 0, frames, images=False)
    return yaml.safe_load((folder / "keypoints_left.yaml").read_text()), json.loads((folder / "ground_truth.json").read_text())


def test_conventions_facing_and_swapped_dot_ids(tmp_path: Path) -> None:
    exact = LabelStyle(sigma_px=0.0, first_frame_factor=1.0, swap_rate=0.0, extra_rate=1.0)
    world = World(conventions=ConventionsAxis("facing"), labels=exact)
    s = make_session(4, SIZE, noise="none", world=world)
    kp, gt = _labelled(s, 4, tmp_path / "facing")
    truth = simulate_video(s, 0, 4)
    checked = 0
    for arm, off in (("PSM1", 0), ("PSM3", 7)):
        k3 = truth[arm].keypoints  # left camera frame: the camera sits at the origin
        uv = s.rig.project(k3.reshape(-1, 3), "left").reshape(4, 7, 2)
        for n in range(4):
            for lo, hi in ((0, 6), (1, 5)):
                near = lo if np.linalg.norm(k3[n, lo]) < np.linalg.norm(k3[n, hi]) else hi
                got = kp[n][lo + 1 + off]
                if got is not None:
                    np.testing.assert_array_equal(got, np.round(uv[n, near]))
                    checked += 1
    assert checked >= 4
    assert all(e["pairs"] for e in gt["labels"]["dot_ids_left"])
    # a labeller who swaps every frame's pairs: id 1 is always the table's id-7 dot
    swapped = make_session(4, SIZE, noise="none", world=World(conventions=ConventionsAxis("fixed", "frame", 1.0),
                                                              labels=exact))
    kp, gt = _labelled(swapped, 4, tmp_path / "swapped")
    uv = swapped.rig.project(truth["PSM1"].keypoints.reshape(-1, 3), "left").reshape(4, 7, 2)
    for n in range(4):
        if kp[n][1] is not None:
            np.testing.assert_array_equal(kp[n][1], np.round(uv[n, 6]))
    assert len(gt["labels"]["dot_ids_left"]) == 4 * len(ARMS)
    with pytest.raises(ValueError, match="dots"):
        ConventionsAxis("nearest")


def test_appearance_changes_colour_texture_and_compression_but_not_the_mask() -> None:
    plain = make_session(6, (128, 96), noise="none")
    look = AppearanceAxis(instrument_tint=(2.0, 2.0, 2.0), tissue_contrast=2.0, jpeg_quality=20)
    varied = make_session(6, (128, 96), noise="none", world=World(appearance=look))
    t = simulate_video(plain, 0, 2)
    v0, v1 = plain.scene.render(_states(plain, t, 1), "left"), varied.scene.render(_states(plain, t, 1), "left")
    np.testing.assert_array_equal(v0.mask, v1.mask)
    inst = v0.mask > 0
    assert inst.sum() > 50 and v1.radiance[inst].mean() > 1.3 * v0.radiance[inst].mean()
    a0, a1 = plain.scene.tissue.albedo[..., 0], varied.scene.tissue.albedo[..., 0]  # red: nothing clipped
    assert a1.std() > 1.8 * a0.std()
    grid = plain.scene.grids["left"]
    imgs = [finish(v0, grid, [], "left", imp, np.random.default_rng(0), 0.2)
            for imp in (plain.imperfections, replace(imperfections(look), read_noise=plain.imperfections.read_noise,
                                                         shot_noise=plain.imperfections.shot_noise))]
    assert 0.5 < np.abs(imgs[0].astype(float) - imgs[1]).mean() < 20  # a JPEG round trip at quality 20


def test_camera_axis_is_in_the_rig_and_the_ini(tmp_path: Path) -> None:
    cam = CameraAxis(focal_scale=1.2, principal_shift=(0.05, -0.02), distortion_scale=0.5)
    inis = []
    for name, world in (("plain", World()), ("camera", World(camera=cam))):
        folder = write_twin(tmp_path / name, frames=2, size=SIZE, seed=3, images=False, progress=False, world=world)[0]
        cp = configparser.ConfigParser()
        cp.read(folder / "StereoCalibrationDVRK.ini")
        inis.append(cp["StereoLeft"])
    assert float(inis[1]["fc_x"]) == pytest.approx(1.2 * float(inis[0]["fc_x"]), rel=1e-6)
    assert float(inis[1]["cc_x"]) == pytest.approx(float(inis[0]["cc_x"]) + 0.05 * SIZE[0], abs=1e-5)
    assert float(inis[1]["kc_0"]) == pytest.approx(0.5 * float(inis[0]["kc_0"]), abs=1e-8)


def test_motion_axis_still_and_fast() -> None:
    def spans(world: World, frames: int, seed: int = 1) -> np.ndarray:
        s = make_session(seed, SIZE, noise="none", world=world)
        out = []
        for t in simulate_video(s, 0, frames).values():
            tip = t.keypoints[:, 3:5].mean(1)
            c = tip - tip.mean(0)
            ax = np.linalg.svd(c, full_matrices=False)[2]
            out.append([np.ptp(c @ ax[-1]), np.ptp(c @ ax[0]), np.linalg.norm(np.diff(tip, axis=0), axis=1).mean()])
        return np.array(out)

    plain = spans(World(), 200)
    still = spans(World(motion=MotionAxis(amplitude=0.05, articulation=0.08)), 200)
    assert np.all(still[:, 0] < 3.5e-3) and np.all(still[:, 1] < 0.3 * plain[:, 1])
    # the tip's mean speed over a few sessions (one trajectory's speed varies a lot by itself)
    fast = sum(spans(World(motion=MotionAxis(speed=3.0)), 100, seed)[:, 2].sum() for seed in range(3))
    assert fast > 2.0 * sum(spans(World(), 100, seed)[:, 2].sum() for seed in range(3))


def test_kinematic_levels_and_extra_insertion_bias_and_hysteresis() -> None:
    def size(level: str) -> float:
        return np.mean([np.abs(sample_error_model(level, np.random.default_rng(i)).offset[:3]).sum() for i in range(20)])

    assert 0.0 == size("none") < size("low") < size("realistic") < size("severe")
    kin = KinematicsAxis(level="none", insertion_bias=0.004)
    s = make_session(2, SIZE, noise="realistic", world=World(kinematics=kin))
    assert s.noise == "none"
    t = simulate_video(s, 0, 3)["PSM1"]
    np.testing.assert_allclose(t.q_rep - t.q, np.tile([0, 0, 0.004, 0, 0, 0], (3, 1)), atol=1e-15)
    real = make_session(2, SIZE, world=World(kinematics=KinematicsAxis(hysteresis=2.0)))
    np.testing.assert_allclose(real.errors["PSM3"].backlash, 2.0 * make_session(2, SIZE).errors["PSM3"].backlash)


def test_lag_axis_sets_the_lag_and_shifts_the_kinematics(tmp_path: Path) -> None:
    world = next(w for w in (_draw("severe", ["lag"], seed) for seed in range(20)) if abs(w.lag.frames) >= 3)
    L = world.lag.frames
    folder = write_twin(tmp_path / "lag", frames=12, size=SIZE, seed=5, noise="none", images=False,
                        progress=False, world=world)[0]
    gt = json.loads((folder / "ground_truth.json").read_text())
    assert gt["lag"] == L and gt["world"]["lag"] == {"frames": L}
    jp = yaml.safe_load((folder / "api_jp_data.yaml").read_text())
    true = np.array(gt["arms"]["PSM1"]["frames"]["joints"])
    for k in range(max(0, L), min(12, 12 + L)):  # kinematics sample k is image frame k - L
        np.testing.assert_allclose(jp[str(k)]["PSM1"], true[k - L], atol=1e-12)
    explicit = write_twin(tmp_path / "explicit", frames=12, size=SIZE, seed=5, noise="none", images=False,
                          progress=False, world=world, lag=0)[0]
    assert json.loads((explicit / "ground_truth.json").read_text())["lag"] == 0


def test_label_levels_and_swap_rate() -> None:
    lo, hi = _draw("low", ["labels"]).labels, _draw("severe", ["labels"]).labels
    assert lo.sigma_px < hi.sigma_px and lo.swap_rate < hi.swap_rate
    rng = np.random.default_rng(0)
    uv = np.array([[10, 10], [20, 20], [30, 30], [40, 40], [50, 50], [20, 30], [10, 30]], float)
    vis = np.ones(7, bool)
    style = LabelStyle(sigma_px=0.0, swap_rate=hi.swap_rate)
    swaps = np.mean([bool(label_frame({"PSM1": uv}, {"PSM1": vis}, SIZE, 1, style, rng).swapped) for _ in range(600)])
    assert swaps == pytest.approx(hi.swap_rate, abs=0.05)


def test_world_file_round_trip_and_bad_keys(tmp_path: Path) -> None:
    world = _draw("severe", seed=9)
    for name, dump in (("w.yaml", yaml.safe_dump), ("w.json", json.dumps)):
        (tmp_path / name).write_text(dump(world.to_dict()))
        assert load_world(tmp_path / name) == world
    (tmp_path / "part.yaml").write_text("lag: {frames: 3}\nmotion: {speed: 2.0}\n")
    assert load_world(tmp_path / "part.yaml") == World(lag=LagAxis(3), motion=MotionAxis(speed=2.0))
    (tmp_path / "bad.yaml").write_text("geometry: {shaft_radiu: 0.004}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*shaft_radiu"):
        load_world(tmp_path / "bad.yaml")
    (tmp_path / "bad2.yaml").write_text("conventions: {dots: nearest}\n")
    with pytest.raises(ConfigError, match=r"bad2\.yaml.*dots"):
        load_world(tmp_path / "bad2.yaml")


def test_cli_vary_and_world_file(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from surgcalib.cli import load_commands

    app = load_commands()
    args = ["synth", "--n-frames", "3", "--size", "96x80", "--images", "none", "--seed", "2"]
    r = CliRunner().invoke(app, [*args[:1], "--out", str(tmp_path / "v"), *args[1:], "--vary", "severe",
                                 "--vary-axes", "geometry,lag"])
    assert r.exit_code == 0, r.output
    gt = json.loads((tmp_path / "v" / "000000" / "ground_truth.json").read_text())
    assert gt["world"] == _draw("severe", ["geometry", "lag"], seed=2).to_dict()
    (tmp_path / "w.json").write_text(json.dumps(gt["world"]))
    r = CliRunner().invoke(app, [*args[:1], "--out", str(tmp_path / "w"), *args[1:], "--world", str(tmp_path / "w.json")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "w" / "000000" / "ground_truth.json").read_bytes() == (
        tmp_path / "v" / "000000" / "ground_truth.json").read_bytes()
    (tmp_path / "bad.yaml").write_text("camera: {focal: 1.1}\n")
    r = CliRunner().invoke(app, [*args[:1], "--out", str(tmp_path / "b"), *args[1:], "--world", str(tmp_path / "bad.yaml")])
    assert r.exit_code == 2 and "bad.yaml" in r.output and "focal" in r.output
    r = CliRunner().invoke(app, [*args[:1], "--out", str(tmp_path / "c"), *args[1:], "--vary", "low", "--world",
                                 str(tmp_path / "w.json")])
    assert r.exit_code == 2 and "not both" in r.output
