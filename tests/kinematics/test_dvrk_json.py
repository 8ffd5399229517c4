"""The dVRK JSON reader: the five shared configs, comments, the built-in copies, malformed files."""

from __future__ import annotations

import math

import pytest
import torch

from surgcalib.errors import ConfigError
from surgcalib.kinematics import PSM, builtin_config, load_dh_chain, load_tool, read_dvrk_json, strip_json_comments

FILES = ("PSM.json", "PSM_Si.json", "ECM.json", "LARGE_NEEDLE_DRIVER_400006.json", "LARGE_NEEDLE_DRIVER_420006.json")


def _q(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(n, 6, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor([1.2, 0.8, 0, 3.0, 1.2, 1.2])
    q[:, 2] = 0.05 + 0.18 * torch.rand(n, generator=g, dtype=torch.float64)
    return q


def test_reads_all_five_shared_files(shared_dir):
    dvrk = shared_dir / "dvrk"
    chains = {name: load_dh_chain(dvrk / name) for name in FILES}
    assert chains["PSM.json"].names == ("yaw", "pitch", "insertion")
    assert chains["PSM_Si.json"].names == ("yaw", "pitch", "insertion")
    assert chains["ECM.json"].names == ("yaw", "pitch", "insertion", "roll")  # older "links" key
    assert [j.type for j in chains["ECM.json"].joints] == ["revolute", "revolute", "prismatic", "revolute"]
    assert chains["ECM.json"].joints[2].offset == pytest.approx(-0.3822)
    assert chains["PSM.json"].joints[2].offset == pytest.approx(-0.4318)
    assert chains["PSM_Si.json"].joints[2].offset == pytest.approx(-0.4826)
    assert chains["PSM.json"].joints[2].qmax == pytest.approx(0.24)
    ecm = chains["ECM.json"].forward(torch.tensor([0.1, 0.2, 0.05, 0.3], dtype=torch.float64))
    assert ecm.shape == (5, 4, 4)
    # the ECM's scope tip lies on its RCM line at insertion + offset + D4
    assert torch.linalg.norm(ecm[-1, :3, 3]).item() == pytest.approx(abs(0.05 - 0.3822 + 0.3829), abs=1e-12)
    for name in FILES[3:]:
        tool = load_tool(dvrk / name)
        assert tool.chain.names == ("roll", "wrist_pitch", "wrist_yaw")
        expected = torch.tensor([[0, -1, 0, 0], [0, 0, 1, 0], [-1, 0, 0, 0], [0, 0, 0, 1]], dtype=torch.float64)
        torch.testing.assert_close(tool.tooltip_offset, expected)
        assert tool.jaw_qmax == pytest.approx(1.39626)
    assert load_tool(dvrk / FILES[3]).jaw_qmin == pytest.approx(-0.698132)
    assert load_tool(dvrk / FILES[4]).jaw_qmin == pytest.approx(-0.349066)
    assert load_tool(dvrk / FILES[3]).chain.joints[0].D == pytest.approx(0.4162)
    assert load_tool(dvrk / FILES[4]).chain.joints[0].D == pytest.approx(0.4670)


@pytest.mark.parametrize(
    "arm,tool,builtin",
    [("PSM.json", "LARGE_NEEDLE_DRIVER_400006.json", PSM.classic_lnd),
     ("PSM_Si.json", "LARGE_NEEDLE_DRIVER_420006.json", PSM.si_lnd)],
)
def test_user_json_gives_builtin_fk(shared_dir, arm, tool, builtin):
    user = PSM.from_dvrk_json(shared_dir / "dvrk" / arm, shared_dir / "dvrk" / tool)
    q, jaw = _q(), torch.linspace(-0.3, 1.2, 16, dtype=torch.float64)
    a, b = user.forward(q, jaw), builtin().forward(q, jaw)
    for field in ("frames", "T_rcm_tip", "parts", "tips", "keypoints"):
        torch.testing.assert_close(getattr(a, field), getattr(b, field), rtol=0, atol=1e-15)
    assert user.jaw_limits == builtin().jaw_limits


@pytest.mark.parametrize("name", FILES)
def test_builtin_copies_equal_shared_files(shared_dir, name):
    assert builtin_config(name) == read_dvrk_json(shared_dir / "dvrk" / name)


def test_comments_are_blanked_but_strings_kept(tmp_path):
    text = (
        '/* header\n   over two lines */\n{\n'
        '  "url": "http://example.org/a//b", // trailing\n'
        '  "quote": "say \\"/* not a comment */\\" ok",\n'
        '  /* inline */ "x": 1.5 // end\n}\n'
    )
    stripped = strip_json_comments(text)
    assert len(stripped) == len(text) and stripped.count("\n") == text.count("\n")
    f = tmp_path / "c.json"
    f.write_text(text)
    data = read_dvrk_json(f)
    assert data == {"url": "http://example.org/a//b", "quote": 'say "/* not a comment */" ok', "x": 1.5}


def _write(tmp_path, text, name="bad.json"):
    f = tmp_path / name
    f.write_text(text)
    return f


def test_syntax_error_names_file_line_and_column(tmp_path):
    f = _write(tmp_path, '// comment\n{\n  "DH": {"joints": []}\n  "jaw": {}\n}\n')
    with pytest.raises(ConfigError, match=r"bad\.json: invalid JSON at line 4 col 3"):
        read_dvrk_json(f)


def test_unclosed_block_comment(tmp_path):
    f = _write(tmp_path, '{\n  /* never closed\n  "a": 1\n}\n')
    with pytest.raises(ConfigError, match=r"bad\.json: '/\*' comment opened at line 2 col 3 is never closed"):
        read_dvrk_json(f)


def test_missing_file():
    with pytest.raises(ConfigError, match=r"nope\.json: cannot read"):
        read_dvrk_json("/nonexistent/nope.json")


JOINT = '{"name": "yaw", "type": "revolute", "alpha": 1.5708, "A": 0, "theta": 0, "D": 0, "offset": 0, "qmin": -1, "qmax": 1}'


@pytest.mark.parametrize(
    "text,match",
    [
        ('{"joints": []}', r"missing object 'DH'"),
        ('{"DH": {"convention": "standard", "joints": [' + JOINT + "]}}", r"DH\.convention must be 'modified'"),
        ('{"DH": {"joints": []}}', r"DH\.joints must be a non-empty list"),
        ('{"DH": {"joints": [' + JOINT.replace('"D": 0, ', "") + "]}}", r"DH\.joints\[0\] \(yaw\) is missing key 'D'"),
        ('{"DH": {"joints": [' + JOINT.replace('"revolute"', '"spherical"') + "]}}", r"type must be 'revolute' or 'prismatic'"),
        ('{"DH": {"joints": [' + JOINT.replace('"A": 0', '"A": "zero"') + "]}}", r"DH\.joints\[0\] \(yaw\)\.A must be a finite number"),
        ('{"DH": {"joints": [' + JOINT.replace('"qmin": -1', '"qmin": 2') + "]}}", r"qmin \(2\.0\) > qmax \(1\.0\)"),
        ("[1, 2]", r"expected a JSON object at the top level"),
    ],
)
def test_malformed_chain(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        load_dh_chain(_write(tmp_path, text))


def test_bad_tooltip_offset_and_wrong_chain(shared_dir, tmp_path):
    tool = (shared_dir / "dvrk" / "LARGE_NEEDLE_DRIVER_400006.json").read_text()
    skewed = tool.replace("[ 0.0, -1.0,  0.0,  0.0]", "[ 0.0, -2.0,  0.0,  0.0]")
    assert skewed != tool
    with pytest.raises(ConfigError, match=r"tooltip_offset must be a rigid transform"):
        load_tool(_write(tmp_path, skewed, "skewed.json"))
    with pytest.raises(ConfigError, match=r"tooltip_offset must be a finite 4x4 matrix"):
        load_tool(_write(tmp_path, '{"DH": {"joints": [' + JOINT + ']}, "tooltip_offset": [[1, 0], [0, 1]]}', "t.json"))
    # an ECM (4 joints) is not a PSM arm; a PSM arm file is not a tool
    with pytest.raises(ConfigError, match=r"arm chain must have joints of types"):
        PSM.from_dvrk_json(shared_dir / "dvrk" / "ECM.json", shared_dir / "dvrk" / "LARGE_NEEDLE_DRIVER_400006.json")
    with pytest.raises(ConfigError, match=r"PSM\.json \+ PSM\.json: the tool chain must have"):
        PSM.from_dvrk_json(shared_dir / "dvrk" / "PSM.json", shared_dir / "dvrk" / "PSM.json")


def test_builtin_config_unknown_name():
    with pytest.raises(ConfigError, match=r"no built-in dVRK config 'PSM2\.json'; available: \["):
        builtin_config("PSM2.json")


def test_missing_limits_mean_unbounded(tmp_path):
    chain = load_dh_chain(_write(tmp_path, '{"DH": {"joints": [' + JOINT.replace(', "qmin": -1, "qmax": 1', "") + "]}}"))
    assert chain.joints[0].qmin == -math.inf and chain.joints[0].qmax == math.inf
