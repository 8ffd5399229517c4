"""Rendering the model: silhouettes and part labels against exact ray casting of the geometry.

Bounds (measured at 20k Gaussians, 320x256, f = 450 px, 70-150 mm): silhouette IoU 0.93-0.97
against the ray-cast procedural geometry, so the test asks for > 0.90; labels agree with the
visible part on > 97% of the pixels both cover. The pose comes from surgcalib.kinematics.
"""

import numpy as np
import pytest
import torch

from surgcalib.instrument import PARTS, lnd_part_meshes, pose_from_paper, procedural, render_scene
from surgcalib.render import PinholeCamera

from .analytic import visible_parts
from .conftest import paper_pose


@pytest.fixture(scope="module")
def model20k():
    return procedural(20000, seed=0)


POSES = {
    "side_100mm": ([0.3, 1.2, 0.2], [0.0, 0.0, 0.10], 0.5, 0.4, -0.3),
    "oblique_70mm": ([1.9, 0.4, -0.3], [0.004, -0.003, 0.07], -0.6, 0.1, -0.6),
}


@pytest.mark.parametrize("name", sorted(POSES))
def test_silhouette_and_labels_match_ray_cast_geometry(model20k, psm, camera320, name):
    T = pose_from_paper(psm, paper_pose(*POSES[name])).T_cam_parts
    out = model20k.render(T.float(), camera320)
    meshes = lnd_part_meshes()
    vis = visible_parts([meshes[p] for p in PARTS], T.numpy(), camera320.K.numpy(), 320, 256)
    truth = vis >= 0
    sil = out.alpha.numpy() > 0.5
    assert truth.sum() > 3000  # the instrument is well in view
    iou = (sil & truth).sum() / (sil | truth).sum()
    assert iou > 0.90, f"silhouette IoU {iou:.3f}"
    both = sil & truth
    label = out.label_alpha.numpy().argmax(-1)
    agree = (label[both] == vis[both]).mean()
    assert agree > 0.97, f"label agreement {agree:.3f}"
    for i, part in enumerate(PARTS):
        if (vis == i).sum() > 150:
            a, b = (label == i) & sil, vis == i
            assert (a & b).sum() / (a | b).sum() > 0.6, part
    # label channels are visible coverage: they add up to the silhouette
    assert torch.allclose(out.label_alpha.sum(-1), out.alpha, atol=1e-4)


def test_keypoints_from_the_same_kinematics_land_on_their_parts(model20k, psm, camera320):
    """Projected jaw tips (ids 4, 5) and the shaft line fall on the rendered jaws and shaft."""
    pose = pose_from_paper(psm, paper_pose(*POSES["side_100mm"]))
    out = model20k.render(pose.T_cam_parts.float(), camera320)
    feats = pose.project(camera320.K)
    lab = out.label_alpha.numpy()
    for kp_index, part in ((3, "jaw_left"), (4, "jaw_right")):
        u, v = feats.keypoints[kp_index].numpy()
        # the tip is the apex of its jaw: some of that jaw's coverage within 2 px
        win = lab[int(round(v)) - 2:int(round(v)) + 3, int(round(u)) - 2:int(round(u)) + 3, PARTS.index(part)]
        assert win.max() > 0.3, part
    # points along the projected shaft centreline, 5-40 mm proximal of the pitch axis, are shaft pixels
    a, b = feats.shaft_points.numpy()
    for s in np.linspace(0.1, 0.8, 8):
        u, v = a + s * (b - a)
        if 0 <= u < 320 and 0 <= v < 256:
            assert lab[int(round(v)), int(round(u)), 0] > 0.9


def test_two_arm_scene_occludes_by_depth(psm, camera320):
    model = procedural(6000, seed=2)
    front = pose_from_paper(psm, paper_pose([0.0, 1.5708, 0.0], [0.0, 0.0, 0.08], 0.0, 0.0, 0.0)).T_cam_parts
    back = pose_from_paper(psm, paper_pose([1.5708, 0.0, 0.0], [0.0, -0.05, 0.13], 0.0, 0.0, 0.0)).T_cam_parts
    scene = render_scene([(model, front.float(), 1), (model, back.float(), 3)], camera320)
    assert scene.label_alpha.shape == (256, 320, 4)
    alone = [model.render(T.float(), camera320, label=k, n_labels=4) for T, k in ((front, 1), (back, 3))]
    overlap = (alone[0].alpha > 0.9) & (alone[1].alpha > 0.9)
    assert overlap.sum() > 50  # the two shafts cross
    # where they cross, the nearer arm (PSM1, label 1) owns the pixel
    assert (scene.label_alpha[..., 1][overlap] > 0.9).all()
    # ...and the arm behind shows only through the front one's transparency
    assert (scene.label_alpha[..., 3][overlap] <= 1.0 - alone[0].alpha[overlap] + 1e-4).all()
    only_back = (alone[1].alpha > 0.9) & (alone[0].alpha < 0.01)
    assert (scene.label_alpha[..., 3][only_back] > 0.85).all()
    assert not scene.label_alpha[..., [0, 2]].any()


def test_batched_render_equals_single_views(small_model, psm):
    cam = PinholeCamera(torch.tensor([[200.0, 0, 79.5], [0, 200.0, 63.5], [0, 0, 1]]), 160, 128)
    T = torch.stack([pose_from_paper(psm, paper_pose([0.3, 1.2, 0.2 * k], [0.0, 0.0, 0.09], 0.3 * k, 0.2, -0.2))
                     .T_cam_parts for k in range(2)]).float()
    m = small_model.with_sh_degree(1)
    batch = m.render(T, cam)
    for b in range(2):
        one = m.render(T[b], cam)
        assert torch.allclose(one.rgb, batch.rgb[b], atol=1e-5) and torch.allclose(one.alpha, batch.alpha[b], atol=1e-5)
    sil = m.render(T, cam, mode="silhouette")
    assert sil.rgb is None and torch.allclose(sil.alpha, batch.alpha, atol=1e-5)
