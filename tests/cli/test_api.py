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
