"""``surgcalib import VIDEO --csv FILE --camera FILE``: a twin's videos and its kinematics as a CSV (twice
the video rate, one row per sample) import to the same recording as the original folder."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
import yaml
from scipy.spatial.transform import Rotation
from test_import_bag import (  # noqa: F401
    ARMS,
    assert_same_recording,
    camera_infos,
    original,
    samples,
    with_labels,
)
from typer.testing import CliRunner

from surgcalib.data import load_recording
from surgcalib.data.importers import import_csv
from surgcalib.errors import DataError

OFFSET_S = 100.0


def write_csv(path: Path, root: Path) -> Path:
    """The kinematics of video 0 of ``root`` as the documented CSV columns, times from ``OFFSET_S``."""
    rec = load_recording(root, 0, size=None)
    dt = round(1e9 / 6.0)
    columns = ("q1", "q2", "q3", "q4", "q5", "q6", "jaw", "x", "y", "z", "qx", "qy", "qz", "qw")
    header = ["time"] + [f"{a}_{c}" for a in ARMS for c in columns]
    rows = {}
    for arm in ARMS:
        arm_samples = samples(rec, arm, dt)
        for t, q, T, jaw in arm_samples:
            row = rows.setdefault(t, {"time": OFFSET_S + (t - arm_samples[0][0]) / 1e9})
            quat = Rotation.from_matrix(T[:3, :3]).as_quat()
            row |= dict(zip([f"{arm}_{c}" for c in columns], [*q, jaw, *T[:3, 3], *quat]))
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, header)
        w.writeheader()
        w.writerows(rows[t] for t in sorted(rows))
    rec.close()
    return path


def write_camera_yaml(path: Path, root: Path) -> Path:
    """Both cameras as ROS camera-calibration YAML under ``left`` / ``right``."""
    rec = load_recording(root, 0, size=None)
    out = {}
    for side, c in camera_infos(rec).items():
        out[side] = {"image_width": c["size"][0], "image_height": c["size"][1], "distortion_model": "plumb_bob",
                     "camera_matrix": {"rows": 3, "cols": 3, "data": c["K"].reshape(-1).tolist()},
                     "distortion_coefficients": {"rows": 1, "cols": 5, "data": list(map(float, c["D"]))},
                     "rectification_matrix": {"rows": 3, "cols": 3, "data": c["R"].reshape(-1).tolist()},
                     "projection_matrix": {"rows": 3, "cols": 4, "data": c["P"].reshape(-1).tolist()}}
    path.write_text(yaml.safe_dump(out))
    rec.close()
    return path


def test_video_and_csv_import_to_the_original_recording(original, tmp_path):  # noqa: F811
    from surgcalib.cli import load_commands

    folder = original / "000000"
    table, camera = write_csv(tmp_path / "kin.csv", original), write_camera_yaml(tmp_path / "cam.yaml", original)
    r = CliRunner().invoke(load_commands(), [
        "import", str(folder / "regular" / "left_video.mp4"), "--csv", str(table), "--camera", str(camera),
        "--right-video", str(folder / "regular" / "right_video.mp4"), "--time-offset", str(OFFSET_S),
        "--out", str(tmp_path / "out"), "--video", "0", "--no-progress"])
    assert r.exit_code == 0, r.output
    with_labels(tmp_path / "out" / "000000", original)
    assert_same_recording(tmp_path / "out", original)
    info = json.loads((tmp_path / "out" / "000000" / "import.json").read_text())
    assert info["kind"] == "video + csv" and info["frames"]["written"] == 12
    assert info["streams"]["PSM3"]["jaw"]["rate_hz"] == pytest.approx(12.0, rel=1e-6)


def test_an_ini_camera_and_frame_times(original, tmp_path):  # noqa: F811
    folder = original / "000000"
    table = write_csv(tmp_path / "kin.csv", original)
    times = tmp_path / "times.csv"
    times.write_text("time\n" + "".join(f"{OFFSET_S + n / 6.0!r}\n" for n in range(12)))
    out = import_csv(folder / "regular" / "left_video.mp4", table, folder / "StereoCalibrationDVRK.ini",
                     tmp_path / "out", 0, right_video=folder / "regular" / "right_video.mp4", frame_times=times,
                     pairing="interpolate", tolerance_ms=100.0, progress=False)  # samples 83 ms apart
    with_labels(out, original)
    assert_same_recording(tmp_path / "out", original)
    ini = "StereoCalibrationDVRK.ini"
    assert (out / ini).read_text() == (folder / ini).read_text()  # the same values, the same R convention
    assert json.loads((out / "import.json").read_text())["ini_R"].startswith("R_0..R_8 as in")


def test_bad_csv_cells_and_columns_name_the_file(original, tmp_path):  # noqa: F811
    folder = original / "000000"
    table = write_csv(tmp_path / "kin.csv", original)
    lines = table.read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[2], "abc", 1)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    args = (folder / "regular" / "left_video.mp4", bad, folder / "StereoCalibrationDVRK.ini", tmp_path / "out", 0)
    with pytest.raises(DataError, match=r"bad.csv: line 4, column PSM1_q2: 'abc' is not a number"):
        import_csv(*args, progress=False)
    shutil.copy(table, bad)
    with pytest.raises(DataError, match=r"bad.csv: PSM2 has no column PSM2_q1"):
        import_csv(*args, arms=["PSM2"], progress=False)
    assert not (tmp_path / "out").exists()


def test_csv_as_spreadsheets_and_loggers_write_it(original, tmp_path):  # noqa: F811
    """A byte-order mark (Excel's CSV UTF-8) and ECM columns beside the arms import (the ECM noted, not an
    arm); times in nanoseconds are an error that says so; --time-offset with --frame-times is refused."""
    from surgcalib.errors import ConfigError

    folder = original / "000000"
    table = write_csv(tmp_path / "kin.csv", original)
    lines = table.read_text().splitlines()
    lines = [lines[0] + ",ECM_q1,ECM_q2,ECM_q3,ECM_q4"] + [ln + ",0.1,0.2,0.05,0.3" for ln in lines[1:]]
    spread = tmp_path / "excel.csv"
    spread.write_bytes(b"\xef\xbb\xbf" + ("\n".join(lines) + "\n").encode())
    video, ini = folder / "regular" / "left_video.mp4", folder / "StereoCalibrationDVRK.ini"
    out = import_csv(video, spread, ini, tmp_path / "out", 0, time_offset_s=OFFSET_S, progress=False)
    info = json.loads((out / "import.json").read_text())
    assert sorted(info["streams"]) == sorted(ARMS) and any("columns of ECM not imported" in n for n in info["notes"])
    header, *rows = table.read_text().splitlines()
    ns = tmp_path / "ns.csv"
    ns.write_text("\n".join([header] + [f"{float(r.split(',')[0]) * 1e9 + 1.7e18!r}," + r.split(",", 1)[1]
                                        for r in rows]) + "\n")
    with pytest.raises(DataError, match=r"ns.csv: column time: times up to .* are not seconds"):
        import_csv(video, ns, ini, tmp_path / "out2", 0, progress=False)
    times = tmp_path / "times.csv"
    times.write_text("time\n" + "".join(f"{OFFSET_S + n / 6.0!r}\n" for n in range(12)))
    with pytest.raises(ConfigError, match="--time-offset"):
        import_csv(video, table, ini, tmp_path / "out3", 0, frame_times=times, time_offset_s=1.0, progress=False)
