"""The README's Python API example, run as written on a tiny twin; ``import surgcalib`` stays light."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[2] / "README.md"


def _readme_example() -> str:
    text = README.read_text()
    section = text[text.index("## Python API"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_api_example_runs_on_a_tiny_twin(tmp_path, monkeypatch, capsys):
    from surgcalib.data.synth import write_twin

    write_twin(tmp_path / "data", videos=[0, 1], frames=40, size=(160, 128), fps=6.0, seed=0, progress=False,
               threads=1)
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(_readme_example(), str(README), "exec"), scope)
    cal, ev = scope["cal"], scope["ev"]
    assert cal.path == Path("cal") / "calibration.json" and cal.method == "pnp-kabsch"
    assert sorted(cal.arms) == ["PSM1", "PSM3"]
    T = cal.arms["PSM1"].T_cam_base
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    assert (tmp_path / "report" / "metrics.md").is_file()
    tip = ev.metrics["PSM1"]["overall"]["tip_3d_mm_mean"]
    assert np.isfinite(tip) and f"{tip}" in capsys.readouterr().out


def test_api_names_are_lazy():
    """``import surgcalib`` loads neither torch, numba nor OpenCV; the API names load on first use."""
    code = ("import sys, surgcalib\n"
            "heavy = sorted(m for m in ('torch', 'numba', 'cv2') if m in sys.modules)\n"
            "assert not heavy, heavy\n"
            "assert surgcalib.CalibConfig().method == 'surgcalib'\n"
            "assert surgcalib.Calibration.__name__ == 'Calibration' and callable(surgcalib.evaluate)\n"
            "assert callable(surgcalib.load_recording) and callable(surgcalib.calibrate)\n"
            "try:\n    surgcalib.nothing\nexcept AttributeError:\n    pass\nelse:\n    raise SystemExit(1)\n")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_api_takes_the_dvrk_files_and_the_recorded_base_frame(tmp_path, shared_dir):
    """``surgcalib.calibrate`` passes the kinematics files and the dVRK output's inputs on as the command does."""
    import json

    import surgcalib
    from surgcalib.data.synth import write_twin

    write_twin(tmp_path / "data", videos=[0], frames=24, size=(160, 128), fps=6.0, seed=0, progress=False,
               threads=1)
    B = np.eye(4)
    B[:3, 3] = [0.1, -0.05, 0.2]
    (tmp_path / "B.json").write_text(json.dumps({"PSM1": B.tolist()}))
    dvrk = shared_dir / "dvrk"
    cal = surgcalib.calibrate(tmp_path / "data", 0, tmp_path / "cal", method="pnp-kabsch", arms=["PSM1"],
                              arm_json=str(dvrk / "PSM.json"),
                              tool_json=str(dvrk / "LARGE_NEEDLE_DRIVER_400006.json"),
                              recorded_base_frame=tmp_path / "B.json", camera_frame="ECM")
    assert cal.extra["kinematics"]["PSM1"] == "PSM.json + LARGE_NEEDLE_DRIVER_400006.json"
    np.testing.assert_allclose(cal.arms["PSM1"].recorded_base_frame, B)
    snippet = json.loads((tmp_path / "cal" / "dvrk_base_frame_PSM1.json").read_text())
    assert snippet["base-frame"]["reference-frame"] == "ECM"
    expect = np.diag([-1.0, -1.0, 1.0, 1.0]) @ cal.arms["PSM1"].T_cam_base @ B
    np.testing.assert_allclose(np.asarray(snippet["base-frame"]["transform"]), expect, atol=1e-9)
