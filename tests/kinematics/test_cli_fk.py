"""``surgcalib fk`` prints what PSM.forward computes, in mm."""

from __future__ import annotations

import json
import re

import pytest
import torch
from typer.testing import CliRunner

from surgcalib.cli import load_commands
from surgcalib.kinematics import PSM

Q = "-0.1,0.2,0.12,0.3,0.2,-0.1"


def _run(*args):
    return CliRunner().invoke(load_commands(), ["fk", *args])


def _numbers(line):
    return [float(v) for v in re.findall(r"[-+]\d+\.\d+", line)]


def test_fk_text_output_matches_library():
    res = _run("--q", Q, "--jaw", "0.5")
    assert res.exit_code == 0, res.output
    pose = PSM.classic_lnd().forward(torch.tensor([float(v) for v in Q.split(",")], dtype=torch.float64), 0.5)
    lines = res.output.splitlines()
    assert lines[0] == "Classic PSM + LND 400006"
    rows = [_numbers(ln) for ln in lines if ln.strip().startswith("[")]
    assert len(rows) == 3
    for r, row in enumerate(rows):
        assert row[3] == pytest.approx(float(pose.T_rcm_tip[r, 3]) * 1000, abs=6e-5)
    left = _numbers(next(ln for ln in lines if ln.strip().startswith("left")))
    assert left == pytest.approx((pose.tips[0] * 1000).tolist(), abs=6e-5)
    kp7 = next(ln for ln in lines if ln.strip().startswith("7 "))
    assert _numbers(kp7) == pytest.approx((pose.keypoints[6] * 1000).tolist(), abs=6e-5)


def test_fk_json_si_and_psm3_ids():
    res = _run("--q", Q, "--arm", "si", "--json", "--surgpose-arm", "PSM3")
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    pose = PSM.si_lnd().forward(torch.tensor(out["q"], dtype=torch.float64))
    torch.testing.assert_close(torch.tensor(out["measured_cp_local"], dtype=torch.float64), pose.T_rcm_tip)
    assert sorted(out["keypoints"], key=int) == [str(i) for i in range(8, 15)]


def test_fk_user_json(shared_dir):
    d = shared_dir / "dvrk"
    res = _run("--q", Q, "--json", "--arm-json", str(d / "PSM.json"), "--tool-json", str(d / "LARGE_NEEDLE_DRIVER_400006.json"))
    assert res.exit_code == 0, res.output
    ref = json.loads(_run("--q", Q, "--json").output)
    assert json.loads(res.output)["measured_cp_local"] == ref["measured_cp_local"]


def test_fk_errors_and_help(tmp_path):
    res = _run("--q", "0.1,0.2")
    assert res.exit_code != 0 and "expected 6 comma-separated numbers" in res.output
    res = _run("--q", "0,0,0.3,0,0,0", "--check-limits")
    assert res.exit_code == 2 and "insertion" in res.output
    bad = tmp_path / "bad.json"
    bad.write_text("{ oops }")
    res = _run("--q", Q, "--arm-json", str(bad), "--tool-json", str(bad))
    assert res.exit_code == 2 and "bad.json: invalid JSON at line 1" in res.output
    res = _run("--help")
    assert res.exit_code == 0 and "measured_cp" in res.output and "--tool-json" in res.output
