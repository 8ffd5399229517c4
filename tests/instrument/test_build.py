"""Builders: procedural LND geometry, Gaussians on the surfaces, the dVRK mesh layout vs the URDF."""

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from surgcalib.errors import ConfigError, DataError
from surgcalib.geometry import quat_to_matrix
from surgcalib.instrument import (DVRK_CAUDIER_LAYOUT, PARTS, LNDGeometry, from_meshes, lnd_part_meshes,
                                  load_layout, procedural)
from surgcalib.instrument.mesh_layout import urdf_origin
from surgcalib.kinematics import KEYPOINTS


def test_procedural_counts_seed_and_dimensions():
    a = procedural(4000, seed=3)
    b = procedural(4000, seed=3)
    c = procedural(4000, seed=4)
    assert a.n == 4000 and torch.equal(a.means, b.means) and not torch.equal(a.means, c.means)
    counts = a.counts()
    # Distal parts are denser (3x per area) but the shaft is much larger.
    assert counts["shaft"] > counts["wrist"] > counts["jaw_left"] > 0
    shaft = a.means[a.part_mask("shaft")]
    r = shaft[:, :2].norm(dim=-1)
    s = a.scales[a.part_mask("shaft"), 0]
    side = (shaft[:, 2] > -0.099) & (shaft[:, 2] < -0.001) & (r > 0.003)  # the barrel, not the end caps
    # 8 mm shaft; disc centres sit half a standard deviation inside (48-facet cylinder: <= 9 um off)
    assert torch.allclose(r[side] + 0.5 * s[side], torch.full_like(r[side], 0.004), atol=1e-5)
    assert shaft[:, 2].min() > -0.1001 and shaft[:, 2].max() < 1e-9
    for part in ("jaw_left", "jaw_right"):
        jaw = a.means[a.part_mask(part)]
        assert jaw[:, 2].max() == pytest.approx(0.0102, abs=4e-4)  # 10.2 mm jaws
        sign = 1 if part == "jaw_left" else -1
        assert (sign * jaw[jaw[:, 2] > 0.003][:, 1] > -1e-4).all()  # each jaw on the side it opens to
    wrist = a.means[a.part_mask("wrist")]
    assert wrist[:, 0].max() > 0.0091 and wrist[:, 1].abs().max() < 0.0028 + 1e-6


def test_disc_normals_face_out_of_the_surface():
    m = procedural(3000, seed=0)
    R = quat_to_matrix(m.quats)
    normal = R[..., :, 2]
    shaft = m.part_mask("shaft") & (m.means[:, 2] < -0.01) & (m.means[:, 2] > -0.09)
    radial = torch.nn.functional.normalize(m.means[shaft, :2], dim=-1)
    # flat discs: thin along the normal, the normal radial on the barrel (either orientation)
    assert (normal[shaft, :2] * radial).sum(-1).abs().min() > 0.99
    assert torch.all(m.scales[:, 2] < 0.2 * m.scales[:, 0])


def test_keypoints_lie_on_the_procedural_surface():
    """The keypoint table and the geometry agree: each keypoint is within ~0.6 mm of a part surface."""
    meshes = lnd_part_meshes()
    frame_of = {"shaft": "shaft", "wrist": "wrist", "jaw_left": "jaw_left", "jaw_right": "jaw_right"}
    for kp in KEYPOINTS:
        if kp.frame not in frame_of:
            continue  # the pivot dot sits in DH frame 6 (checked through the renderer in test_render)
        hull = meshes[frame_of[kp.frame]].convex_hull  # every procedural part is convex
        plane_dist = hull.face_normals @ np.array(kp.position) - np.einsum("fi,fi->f", hull.face_normals,
                                                                            hull.triangles[:, 0])
        # max over faces of the signed plane distance: minus the depth inside, the distance near a face
        assert abs(plane_dist.max()) < 6e-4, kp.name


def _xacro(shared_dir):
    roots = [ET.parse(shared_dir / "dvrk" / "meshes" / f).getroot()
             for f in ("psm.base.urdf.xacro", "psm.tool.caudier.urdf.xacro")]
    joints, visuals = {}, {}
    for root in roots:
        for el in root.iter():
            tag = el.tag.split("}")[-1]
            if tag == "joint" and el.get("name") != "fixed":  # "fixed" mounts the macro on its parent
                o = el.find("origin")
                joints[el.get("name")] = dict(
                    parent=el.find("parent").get("link").replace("${prefix}", ""),
                    child=el.find("child").get("link").replace("${prefix}", ""),
                    T=urdf_origin([float(v) for v in o.get("xyz").split()], [float(v) for v in o.get("rpy").split()]),
                    type=el.get("type"))
            elif tag == "link":
                vis = el.find("visual")
                mesh = None if vis is None else vis.find("geometry/mesh")
                if mesh is not None:
                    o = vis.find("origin")
                    visuals.setdefault(mesh.get("filename").split("/")[-1], []).append((
                        el.get("name").replace("${prefix}", ""),
                        urdf_origin([float(v) for v in o.get("xyz").split()], [float(v) for v in o.get("rpy").split()])))
    return joints, visuals


def _urdf_link_poses(joints, q, jaw):
    """Forward kinematics of the URDF tree (RCM = psm_base_link) -> {link: T_rcm_link}."""
    value = {"outer_yaw": q[0], "outer_pitch": q[1], "outer_insertion": q[2], "outer_roll": q[3],
             "outer_wrist_pitch": q[4], "outer_wrist_yaw": q[5], "jaw_mimic_1": jaw / 2, "jaw_mimic_2": jaw / 2}
    poses = {"psm_base_link": np.eye(4)}
    for _ in range(len(joints)):
        for name, j in joints.items():
            if j["parent"] in poses and j["child"] not in poses and (name in value or j["type"] == "fixed"):
                v = value.get(name, 0.0)
                M = np.eye(4)
                if j["type"] == "prismatic":
                    M[2, 3] = v
                elif j["type"] != "fixed":
                    M[:3, :3] = urdf_origin((0, 0, 0), (0, 0, v))[:3, :3]
                poses[j["child"]] = poses[j["parent"]] @ j["T"] @ M
    return poses


@pytest.mark.parametrize("seed", [0, 1])
def test_dvrk_layout_places_meshes_as_the_urdf_does(shared_dir, psm, seed):
    """Every mesh placed by our layout in its part frame (from surgcalib.kinematics) lands where the
    dVRK URDF tree puts it, at random joints."""
    joints, visuals = _xacro(shared_dir)
    rng = np.random.default_rng(seed)
    q = rng.uniform(-0.8, 0.8, 6)
    q[2] = 0.12
    jaw = 0.7
    urdf = _urdf_link_poses(joints, q, jaw)
    parts = psm.forward(torch.tensor(q), torch.tensor(jaw)).parts.numpy()
    checked = 0
    for entry in DVRK_CAUDIER_LAYOUT:
        if entry.file == "procedural":
            continue
        # the jaw mesh is used twice: left link first in the xacro, then the right one
        link, T_link_mesh = visuals[entry.file][1 if entry.part == "jaw_right" else 0]
        if "1_shaft" in entry.file:
            continue  # the yaw pin is attached to the wrist at q6 = 0: checked below
        ours = parts[PARTS.index(entry.part)] @ entry.T_part_mesh
        np.testing.assert_allclose(ours, urdf[link] @ T_link_mesh, atol=1e-4, err_msg=entry.file)
        checked += 1
    assert checked == 4
    q0 = q.copy()
    q0[5] = 0.0
    urdf0 = _urdf_link_poses(joints, q0, jaw)
    wrist = psm.forward(torch.tensor(q0)).parts.numpy()[1]
    pin = next(e for e in DVRK_CAUDIER_LAYOUT if "1_shaft" in e.file)
    link, T_link_mesh = visuals[pin.file][0]
    np.testing.assert_allclose(wrist @ pin.T_part_mesh, urdf0[link] @ T_link_mesh, atol=1e-4)


def test_from_meshes_on_the_dvrk_meshes(shared_dir):
    m = from_meshes(shared_dir / "dvrk" / "meshes", n_gaussians=6000, seed=0)
    assert m.n == 6000 and all(v > 0 for v in m.counts().values())
    assert m.metadata["meshes"]["wrist"][0] == "tool_wrist_caudier_link_1.stl"
    for part, sign in (("jaw_left", 1), ("jaw_right", -1)):
        jaw = m.means[m.part_mask(part)]
        assert jaw[:, 2].max() == pytest.approx(0.0102, abs=4e-4)  # stretched to the LND's jaw length
        assert (sign * jaw[jaw[:, 2] > 0.004][:, 1] > -2e-4).all()
    wrist = m.means[m.part_mask("wrist")]
    assert 0.009 < wrist[:, 0].max() < 0.0115 and wrist[:, 0].min() > -0.0030
    raw = from_meshes(shared_dir / "dvrk" / "meshes", n_gaussians=2000, jaw_length=None)
    assert raw.means[raw.part_mask("jaw_left"), 2].max() > 0.019  # the Caudier jaws as they are (~20 mm)


def test_user_layout_json_and_errors(shared_dir, tmp_path):
    layout = tmp_path / "layout.json"
    layout.write_text(json.dumps({"meshes": [
        {"part": "wrist", "file": "tool_wrist_caudier_link_1.stl", "xyz": [-0.0024, 0, 0], "rpy": [0, -1.5708, 0]},
        {"part": "shaft", "file": "procedural"}]}))
    entries = load_layout(layout)
    assert np.allclose(entries[0].T_part_mesh, DVRK_CAUDIER_LAYOUT[2].T_part_mesh)
    m = from_meshes(shared_dir / "dvrk" / "meshes", layout=layout, n_gaussians=2000)
    assert m.metadata["meshes"]["jaw_left"] == ["procedural"]
    layout.write_text(json.dumps({"meshes": [{"part": "elbow", "file": "x.stl"}]}))
    with pytest.raises(ConfigError, match="unknown part 'elbow'"):
        load_layout(layout)
    layout.write_text("{not json")
    with pytest.raises(ConfigError, match="cannot read the mesh layout"):
        load_layout(layout)
    layout.write_text(json.dumps({"meshes": [{"part": "wrist", "file": "missing.stl"}]}))
    with pytest.raises(DataError, match="missing.stl: mesh file not found"):
        from_meshes(tmp_path, layout=layout, n_gaussians=100)
    with pytest.raises(DataError, match="mesh folder not found"):
        from_meshes(tmp_path / "nope", n_gaussians=100)


def test_obj_mesh_in_millimetres(tmp_path):
    """A user's OBJ in mm, scaled and placed by the layout; parts without an entry stay procedural."""
    import trimesh

    trimesh.creation.box(extents=(9.0, 5.0, 6.0)).export(tmp_path / "wrist.obj")
    (tmp_path / "layout.json").write_text(json.dumps({"meshes": [
        {"part": "wrist", "file": "wrist.obj", "xyz": [0.0045, 0, 0], "scale": 0.001}]}))
    m = from_meshes(tmp_path, n_gaussians=3000, seed=0)  # layout.json found in the folder
    w = m.means[m.part_mask("wrist")]
    assert w[:, 0].min() > -1e-6 and w[:, 0].max() < 0.009 + 1e-6 and w[:, 1].abs().max() < 0.0025 + 1e-6
    assert m.metadata["meshes"]["shaft"] == ["procedural"]


def test_geometry_parameters_are_used():
    m = procedural(2000, seed=0, geometry=LNDGeometry(shaft_length=0.05))
    assert m.means[m.part_mask("shaft"), 2].min() > -0.0501
    assert m.metadata["geometry"]["shaft_length"] == 0.05
