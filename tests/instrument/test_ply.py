"""PLY I/O: exact round trip, the 3DGS layout (read back with plyfile independently), malformed files."""

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from surgcalib.errors import DataError
from surgcalib.instrument import InstrumentModel, load_ply, save_ply


def _randomised(model: InstrumentModel, degree: int, seed: int) -> InstrumentModel:
    g = torch.Generator().manual_seed(seed)
    m = model.with_sh_degree(degree)
    sh = torch.randn(m.sh.shape, generator=g)
    return InstrumentModel(m.means, m.quats, m.log_scales, torch.randn(m.n, generator=g), sh, m.part_index,
                           metadata={"note": "random", "seed": seed})


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_roundtrip_is_exact(small_model, tmp_path, degree):
    m = _randomised(small_model, degree, degree)
    path = tmp_path / "m.ply"
    save_ply(m, path)
    back = load_ply(path)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh", "part_index"):
        a, b = getattr(m, name), getattr(back, name)
        assert a.dtype == b.dtype and torch.equal(a, b), name
    assert back.metadata == {"note": "random", "seed": degree}
    assert not list(tmp_path.glob("*.tmp"))


def test_file_is_standard_3dgs_layout(small_model, tmp_path):
    m = _randomised(small_model, 1, 7)
    path = tmp_path / "m.ply"
    save_ply(m, path)
    ply = PlyData.read(str(path))
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    expected = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                + [f"f_rest_{i}" for i in range(9)] + ["opacity", "scale_0", "scale_1", "scale_2",
                                                        "rot_0", "rot_1", "rot_2", "rot_3", "part"])
    assert names == expected
    assert not ply.text and ply.byte_order == "<"
    assert any(c.startswith("surgcalib_instrument_version 1") for c in ply.comments)
    i = 11
    # rot_0 is w (3DGS order); our quats are (x, y, z, w)
    assert v["rot_0"][i] == m.quats[i, 3] and v["rot_1"][i] == m.quats[i, 0]
    # f_rest is channel-major: f_rest_0..2 are R's three degree-1 coefficients, f_rest_3 is G's first
    assert v["f_rest_1"][i] == m.sh[i, 2, 0] and v["f_rest_3"][i] == m.sh[i, 1, 1]
    assert v["scale_2"][i] == m.log_scales[i, 2] and v["opacity"][i] == m.opacity_logits[i]
    assert v["part"][i] == m.part_index[i]


def _write_vertex(path, fields: dict, comments=("surgcalib_instrument_version 1",)):
    n = len(next(iter(fields.values())))
    arr = np.empty(n, dtype=[(k, v.dtype.str) for k, v in fields.items()])
    for k, v in fields.items():
        arr[k] = v
    PlyData([PlyElement.describe(arr, "vertex")], comments=list(comments)).write(str(path))


def _good_fields(n=5):
    f = {c: np.zeros(n, "<f4") for c in ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
                                          "opacity", "scale_0", "scale_1", "scale_2", "rot_1", "rot_2", "rot_3"]}
    f["rot_0"] = np.ones(n, "<f4")
    f["part"] = np.arange(n, dtype="<i4") % 4
    return f


def test_good_minimal_file_loads(tmp_path):
    p = tmp_path / "ok.ply"
    _write_vertex(p, _good_fields())
    m = load_ply(p)
    assert m.n == 5 and m.sh_degree == 0 and torch.equal(m.quats[0], torch.tensor([0.0, 0.0, 0.0, 1.0]))


@pytest.mark.parametrize("mutate, match", [
    (lambda f: f.pop("scale_1"), "lacks the property 'scale_1'"),
    (lambda f: f.pop("part"), "lacks the property 'part'"),
    (lambda f: f.__setitem__("part", np.zeros(5, "<f4")), "'part' must be an integer type"),
    (lambda f: f.__setitem__("x", np.zeros(5, "<i4")), "'x' must be float or double"),
    (lambda f: f.__setitem__("f_rest_0", np.zeros(5, "<f4")), "1 f_rest_\\* properties match no SH degree"),
    (lambda f: f.__setitem__("part", np.array([0, 1, 2, 3, 4], "<i4")), "vertex 4 has part 4"),
    (lambda f: f["y"].__setitem__(2, np.nan), "vertex 2 holds NaN"),
    (lambda f: f["rot_0"].__setitem__(3, 0.0), "vertex 3 has a zero quaternion"),
])
def test_malformed_files_raise_clear_errors(tmp_path, mutate, match):
    f = _good_fields()
    mutate(f)
    p = tmp_path / "bad.ply"
    _write_vertex(p, f)
    with pytest.raises(DataError, match=match) as info:
        load_ply(p)
    assert str(p) in str(info.value)


def test_header_errors(tmp_path):
    p = tmp_path / "plain.ply"
    _write_vertex(p, _good_fields(), comments=())
    with pytest.raises(DataError, match="no 'surgcalib_instrument_version'"):
        load_ply(p)
    _write_vertex(p, _good_fields(), comments=("surgcalib_instrument_version 9",))
    with pytest.raises(DataError, match="version 9 is not supported"):
        load_ply(p)
    _write_vertex(p, _good_fields(), comments=("surgcalib_instrument_version 1", "surgcalib_parts a b"))
    with pytest.raises(DataError, match="header lists parts"):
        load_ply(p)
    p.write_bytes(b"this is not a ply file\n")
    with pytest.raises(DataError, match="not a readable PLY"):
        load_ply(p)
    with pytest.raises(DataError, match="not found"):
        load_ply(tmp_path / "missing.ply")
