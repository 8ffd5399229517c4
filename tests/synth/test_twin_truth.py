"""The twin's ground truth against its own files: masks, labels, stereo, kinematics and lag.

Reads the files with OpenCV/PyYAML/configparser only; the 3D truth comes from ground_truth.json.
"""

from __future__ import annotations

import configparser
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

VIDEOS = ("000000", "000001")


def _yaml(path: Path):
    with open(path) as f:
        return yaml.safe_load(f)


def _stereo(folder: Path):
    ini = configparser.ConfigParser()
    ini.read(folder / "StereoCalibrationDVRK.ini")
    cams = []
    for sec in ("StereoLeft", "StereoRight"):
        s = ini[sec]
        K = np.array([[float(s["fc_x"]), 0, float(s["cc_x"])], [0, float(s["fc_y"]), float(s["cc_y"])], [0, 0, 1]])
        cams.append((K, np.array([float(s[f"kc_{i}"]) for i in range(8)])))
    s = ini["StereoRight"]
    R = np.array([float(s[f"R_{i}"]) for i in range(9)]).reshape(3, 3).T  # MATLAB export: transposed
    T = np.array([float(s[f"T_{i}"]) for i in range(3)]) * 1e-3
    return cams, R, T


def _frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        out.append(img)
    cap.release()
    return out


def _project(p: np.ndarray, K, dist, R=np.eye(3), T=np.zeros(3)) -> np.ndarray:
    uv, _ = cv2.projectPoints(p.reshape(-1, 1, 3), cv2.Rodrigues(R)[0], T, K, dist)
    return uv.reshape(-1, 2)


@pytest.mark.parametrize("video", VIDEOS)
def test_true_keypoints_fall_inside_the_mask(twin_recording: Path, video: str) -> None:
    folder = twin_recording / video
    gt = json.loads((folder / "ground_truth.json").read_text())
    (cams, R, T) = _stereo(folder)
    kernel = np.ones((5, 5), np.uint8)
    hits = total = 0
    for si, side in enumerate(("left", "right")):
        K, dist = cams[si]
        Rs, Ts = (np.eye(3), np.zeros(3)) if side == "left" else (R, T)
        for n in range(gt["n_frames"]):
            mask = cv2.dilate(cv2.imread(str(folder / f"masks_{side}" / f"frame{n}.png"), cv2.IMREAD_UNCHANGED), kernel)
            H, W = mask.shape
            for arm, a in gt["arms"].items():
                kp = np.array(a["frames"]["keypoints_cam"][n])
                vis = np.array(a["frames"][f"visible_{side}"][n])
                uv = np.round(_project(kp, K, dist, Rs, Ts)).astype(int)
                for k in np.flatnonzero(vis):
                    u, v = uv[k]
                    if 0 <= u < W and 0 <= v < H:
                        total += 1
                        hits += int(mask[v, u] == a["label"])
    assert total > 200
    assert hits / total > 0.98, (hits, total)


@pytest.mark.parametrize("video", VIDEOS)
def test_stereo_triangulation_of_labels_recovers_true_3d(twin_recording: Path, video: str) -> None:
    """cv2.undistortPoints + cv2.triangulatePoints on the labels vs the true keypoints, error split by ray.

    The along-ray error must match the stereo noise model (labelling noise of ~0.7 px plus rounding on
    the disparity: sigma_z = Z^2 / (f B) * sigma_d); the lateral error must be sub-millimetre.
    """
    folder = twin_recording / video
    gt = json.loads((folder / "ground_truth.json").read_text())
    (cams, R, T) = _stereo(folder)
    lab = {s: _yaml(folder / f"keypoints_{s}.yaml") for s in ("left", "right")}
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([R, T[:, None]])
    f, B = cams[0][0][0, 0], np.linalg.norm(T)
    sigma_d = np.sqrt(2 * (0.7**2 + 1 / 12))
    z_norm, lateral = [], []
    for n in range(1, gt["n_frames"]):  # the first frame is labelled more loosely
        for arm, a in gt["arms"].items():
            kp = np.array(a["frames"]["keypoints_cam"][n])
            off = 0 if arm == "PSM1" else 7
            for k in range(5):
                pl, pr = lab["left"][n].get(k + 1 + off), lab["right"][n].get(k + 1 + off)
                if pl is None or pr is None:
                    continue
                xl = cv2.undistortPoints(np.array([[pl]], float), *cams[0]).reshape(2, 1)
                xr = cv2.undistortPoints(np.array([[pr]], float), *cams[1]).reshape(2, 1)
                X = cv2.triangulatePoints(P1, P2, xl, xr)
                X = (X[:3] / X[3]).ravel()
                truth = kp[k] if k < 3 else kp[3:5][np.argmin(np.linalg.norm(kp[3:5] - X, axis=1))]
                ray = truth / np.linalg.norm(truth)
                e = X - truth
                along = e @ ray
                z_norm.append(along / (truth[2] ** 2 / (f * B) * sigma_d))
                lateral.append(np.linalg.norm(e - along * ray))
    z_norm, lateral = np.array(z_norm), np.array(lateral)
    assert len(z_norm) > 60
    assert np.median(lateral) < 0.5e-3, np.median(lateral)
    # |N(0,1)| has median 0.67: the along-ray error is the stereo noise, neither much more nor much less
    assert 0.35 < np.median(np.abs(z_norm)) < 1.2, np.median(np.abs(z_norm))


@pytest.mark.parametrize("video", VIDEOS)
def test_masks_agree_with_the_video(twin_recording: Path, video: str) -> None:
    """Instrument pixels are grey/dark, tissue is red: saturation separates them where the masks say.

    The masks are also aligned with the pictures: a saturation classifier overlaps the mask best where
    the mask is, not 3 px beside it.
    """
    folder = twin_recording / video
    kernel = np.ones((5, 5), np.uint8)
    for side in ("left", "right"):
        frames = _frames(folder / "regular" / f"{side}_video.mp4")
        assert len(frames) == 24
        aligned = []
        for n, img in enumerate(frames):
            mask = cv2.imread(str(folder / f"masks_{side}" / f"frame{n}.png"), cv2.IMREAD_UNCHANGED) > 0
            sat = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)[..., 1].astype(float)
            inner = cv2.erode(mask.astype(np.uint8), kernel) > 0
            outer = cv2.erode((~mask).astype(np.uint8), kernel) > 0
            assert inner.sum() > 100
            assert np.median(sat[inner]) + 40 < np.median(sat[outer])
            pred = sat < 0.5 * (np.median(sat[inner]) + np.median(sat[outer]))

            def iou(dx: int, dy: int) -> float:
                m = np.roll(mask, (dy, dx), axis=(0, 1))
                return (pred & m)[8:-8, 8:-8].sum() / (pred | m)[8:-8, 8:-8].sum()

            aligned.append(iou(0, 0) > max(iou(3, 0), iou(-3, 0), iou(0, 3), iou(0, -3)))
        assert np.mean(aligned) > 0.9, aligned


def test_clean_reported_cp_composed_with_true_hand_eye_is_the_true_pose(twin_recording_clean: Path) -> None:
    for video in VIDEOS:
        folder = twin_recording_clean / video
        gt = json.loads((folder / "ground_truth.json").read_text())
        cp = _yaml(folder / "api_cp_data.yaml")
        for arm, a in gt["arms"].items():
            T_cam_base = np.array(a["T_cam_base"])
            for n in range(gt["n_frames"]):
                T = np.eye(4)
                T[:3, :3] = np.array(cp[str(n)][arm]["R"]).reshape(3, 3)
                T[:3, 3] = cp[str(n)][arm]["t"]
                np.testing.assert_allclose(T_cam_base @ T, np.array(a["frames"]["T_cam_tip"][n]), atol=1e-9)


def test_realistic_cp_is_fk_of_reported_joints_and_misses_the_truth(twin_recording: Path) -> None:
    """measured_cp = T_ref_rcm FK(reported joints) exactly, as the dVRK computes it; the error is mm-level."""
    import torch

    from surgcalib.kinematics import PSM

    psm = PSM.classic_lnd()
    folder = twin_recording / "000000"
    gt = json.loads((folder / "ground_truth.json").read_text())
    cp, jp = _yaml(folder / "api_cp_data.yaml"), _yaml(folder / "api_jp_data.yaml")
    N = gt["n_frames"]
    for arm, a in gt["arms"].items():
        q = torch.tensor([jp[str(n)][arm] for n in range(N)], dtype=torch.float64)
        T_fk = np.array(a["T_ref_rcm"]) @ psm.forward(q).T_rcm_tip.numpy()
        T_cp = np.tile(np.eye(4), (N, 1, 1))
        T_cp[:, :3, :3] = np.array([cp[str(n)][arm]["R"] for n in range(N)]).reshape(N, 3, 3)
        T_cp[:, :3, 3] = np.array([cp[str(n)][arm]["t"] for n in range(N)])
        np.testing.assert_allclose(T_cp, T_fk, atol=1e-9)
        tip_rep = np.einsum("ij,nj->ni", np.array(a["T_cam_base"]), np.c_[T_cp[:, :3, 3], np.ones(N)])[:, :3]
        tip_true = np.array(a["frames"]["T_cam_tip"])[:, :3, 3]
        err = np.linalg.norm(tip_rep - tip_true, axis=1)
        assert 1e-3 < err.mean() < 20e-3, err.mean()


@pytest.mark.parametrize("lag", [4, -3])
def test_lag_shifts_kinematics_against_images(tmp_path: Path, lag: int) -> None:
    """Image frame n pairs with kinematics sample n + lag (docs/architecture.md)."""
    from surgcalib.data.synth import write_twin

    N = 10
    (folder,) = write_twin(tmp_path, videos=[0], frames=N, size=(128, 96), seed=3, noise="none", lag=lag,
                           progress=False)
    gt = json.loads((folder / "ground_truth.json").read_text())
    assert gt["lag"] == lag
    cp = _yaml(folder / "api_cp_data.yaml")
    for arm, a in gt["arms"].items():
        T_cam_base = np.array(a["T_cam_base"])
        for n in range(N):
            k = n + lag
            if not 0 <= k < N:
                continue
            T = np.eye(4)
            T[:3, :3] = np.array(cp[str(k)][arm]["R"]).reshape(3, 3)
            T[:3, 3] = cp[str(k)][arm]["t"]
            np.testing.assert_allclose(T_cam_base @ T, np.array(a["frames"]["T_cam_tip"][n]), atol=1e-9)
        # and unshifted pairs do not match: the lag is real
        T0 = np.eye(4)
        T0[:3, :3] = np.array(cp[str(max(-lag, 0) + lag)][arm]["R"]).reshape(3, 3)
        T0[:3, 3] = cp[str(max(-lag, 0) + lag)][arm]["t"]
        wrong = np.array(a["frames"]["T_cam_tip"][max(-lag, 0) + lag])
        assert np.abs(T_cam_base @ T0 - wrong).max() > 1e-6


def test_frames_look_like_an_endoscope_image(twin_recording: Path, tmp_path: Path) -> None:
    """A contact sheet for people to look at (written to the test's tmp dir), and what it must show:
    reddish tissue and darker instruments (stereo geometry is checked by the triangulation test)."""
    folder = twin_recording / "000000"
    left, right = _frames(folder / "regular" / "left_video.mp4"), _frames(folder / "regular" / "right_video.mp4")
    rows = []
    for n in (0, 12, 23):
        mask = cv2.imread(str(folder / "masks_left" / f"frame{n}.png"), cv2.IMREAD_UNCHANGED)
        overlay = left[n].copy()
        overlay[mask == 1] = (0.5 * overlay[mask == 1] + [0, 0, 127]).astype(np.uint8)
        overlay[mask == 3] = (0.5 * overlay[mask == 3] + [127, 0, 0]).astype(np.uint8)
        rows.append(np.concatenate([left[n], right[n], overlay], axis=1))
    sheet = tmp_path / "twin_contact_sheet.png"
    assert cv2.imwrite(str(sheet), np.concatenate(rows, axis=0))
    img = left[12].astype(float)
    mask = cv2.imread(str(folder / "masks_left" / "frame12.png"), cv2.IMREAD_UNCHANGED)
    bg = img[mask == 0].mean(0)  # BGR
    assert bg[2] > 1.4 * bg[1] and bg[2] > 1.4 * bg[0], bg
    inst = img[mask > 0].mean()
    assert inst < bg.mean(), (inst, bg)
