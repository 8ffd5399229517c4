"""The text files of one twin video: SurgPose labels, boxes, kinematics and ini, and ``ground_truth.json``.

:func:`write_files` writes them into the video's folder while it is being built (``writer.write_video``
moves the whole folder into place afterwards, so no reader sees half of it). Formats:
``../shared/docs/surgpose-format.md``; the ground truth's keys are described in ``docs/twin.md``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from surgcalib.data.synth.camera import INI_R_CONVENTION, ini_text
from surgcalib.data.synth.session import Session, VideoTruth
from surgcalib.data.synth.world import World

_Dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


@dataclass
class VideoLabels:
    """What the labeller and the renderer produced for one video (per camera side).

    Attributes:
        keypoints: frame -> id -> ``[x, y]`` or None.
        boxes: frame (str) -> object -> box, or None for an evaluation-only video (no boxes written).
        visible: per arm ``[N, 2, 7]`` whether each true keypoint is unoccluded (left, right).
        swapped: frames and arms whose tips were swapped.
        dot_ids: frames and arms whose dot pairs are labelled the other way round from the table.
    """

    keypoints: dict[str, dict]
    boxes: dict[str, dict] | None
    visible: dict[str, np.ndarray]
    swapped: dict[str, list]
    dot_ids: dict[str, list]


def _dump_yaml(path: Path, data) -> None:
    with open(path, "w") as f:
        yaml.dump(data, f, Dumper=_Dumper, sort_keys=False)


def _mat_list(T: np.ndarray) -> dict[str, list[float]]:
    return {"R": [float(x) for x in T[:3, :3].reshape(-1)], "t": [float(x) for x in T[:3, 3]]}


def write_kinematics(folder: Path, cp: dict[str, np.ndarray], jp: dict[str, np.ndarray],
                     jaw: dict[str, np.ndarray], n: int) -> None:
    """``api_cp_data.yaml`` (``cp[arm] [>=n, 4, 4]``), ``api_jp_data.yaml`` (``jp[arm] [>=n, 6]``) for
    samples ``0..n-1``, and ``gripper_angle.yaml`` with ``jaw[arm]`` as given (arms without a jaw left out)."""
    arms = list(cp)
    _dump_yaml(folder / "api_cp_data.yaml", {str(k): {a: _mat_list(cp[a][k]) for a in arms} for k in range(n)})
    _dump_yaml(folder / "api_jp_data.yaml",
               {str(k): {a: [float(x) for x in jp[a][k]] for a in arms} for k in range(n)})
    _dump_yaml(folder / "gripper_angle.yaml", {a: [float(x) for x in values] for a, values in jaw.items()})


def write_files(folder: Path, session: Session, video: int, frames: int, lag: int,
                truth: dict[str, VideoTruth], labels: VideoLabels) -> None:
    """Every file of one video except the videos and masks."""
    arms = list(session.arms)
    for side in ("left", "right"):
        _dump_yaml(folder / f"keypoints_{side}.yaml", labels.keypoints[side])
        if labels.boxes is not None:
            (folder / f"bbox_{side}.json").write_text(json.dumps(labels.boxes[side]))
    write_kinematics(folder, {a: truth[a].cp for a in arms}, {a: truth[a].q_rep for a in arms},
                     {a: truth[a].jaw_rep[1:] for a in arms}, frames)
    (folder / "StereoCalibrationDVRK.ini").write_text(ini_text(session.rig))
    gt = ground_truth(session, video, frames, lag, truth, labels)
    (folder / "ground_truth.json").write_text(json.dumps(gt))


def ground_truth(session: Session, video: int, frames: int, lag: int, truth: dict[str, VideoTruth],
                 labels: VideoLabels) -> dict:
    """The ``ground_truth.json`` mapping of one video; ``"world"`` only where the world is not ``World()``."""
    import surgcalib

    arms = {}
    for a, arm in session.arms.items():
        t, vis = truth[a], labels.visible[a]
        arms[a] = arm.to_dict() | {
            "error_model": session.errors[a].to_dict(),
            "dot_offsets": session.dot_offsets[a].tolist(),
            "lag": lag,
            "frames": {
                "joints": t.q.tolist(), "jaw": t.jaw.tolist(), "keypoints_cam": t.keypoints.tolist(),
                "T_cam_tip": t.T_cam_tip.tolist(),
                "visible_left": vis[:, 0].tolist(), "visible_right": vis[:, 1].tolist(),
            },
        }
    gt = {
        "generator": f"surgcalib {surgcalib.__version__} synth", "video": video, "seed": session.seed,
        "noise": session.noise, "size": list(session.size), "fps": session.fps, "n_frames": frames,
        "units": "metres, radians; T_a_b maps b-coordinates into a (docs/conventions.md)",
        "lag": lag, "lag_convention": "image frame n pairs with kinematics sample n + lag",
        "frames_note": "per-frame arrays are indexed by image frame and give the TRUE state shown in the images",
        "camera": session.rig.to_dict(),
        "ini_R_convention": INI_R_CONVENTION,
        "arms": arms,
        "kinematic_model": "Classic PSM + LND 400006 (surgcalib.kinematics.PSM.classic_lnd)",
        "dots": session.dots,
        "markers": session.markers,
        "dot_offsets_note": "per arm, offset (m) of each painted dot (by the arm's ids) from the keypoint table "
                            "of docs/conventions.md, in that keypoint's frame; keypoints_cam include it",
        "bbox_objects": {f"obj{i + 1}": a for i, a in enumerate(session.arms)},
        "labels": {"sigma_px": session.labels.sigma_px, "first_frame_factor": session.labels.first_frame_factor,
                   "swap_rate": session.labels.swap_rate, "swapped_left": labels.swapped["left"],
                   "swapped_right": labels.swapped["right"]},
        "tissue_depth_range": list(session.scene.tissue.depth_range),
        "images": labels.boxes is not None,
    }
    if session.world != World():
        gt["world"] = session.world.to_dict()
        gt["labels"] |= {"dot_ids_left": labels.dot_ids["left"], "dot_ids_right": labels.dot_ids["right"],
                         "dot_ids_note": "frames and arms whose dot pairs (shaft ids 1/7, wrist 2/6; + the arm's offset) "
                                         "are labelled the other way round from docs/conventions.md's azimuths"}
    return gt
