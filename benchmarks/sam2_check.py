"""Check surgcalib's SAM 2 adapter against the real SAM 2 code (a model built from its config, random weights).

The project's tests drive the adapter (``surgcalib.perception.sam2``) through a stand-in with
``SAM2VideoPredictor``'s interface, because ``sam2`` cannot be installed beside the project's pinned CPU
torch. This script runs the real thing where ``sam2`` is importable:

1. a digital-twin recording (``write_twin``: 1 video, ``--frames`` frames at ``--size``);
2. SAM 2's own checkpoint-less build, ``build_sam2_video_predictor(CONFIG, None, device="cpu")`` with
   ``torch.manual_seed(0)`` (random weights: the masks are meaningless; what is checked is the code
   path), saved as ``{"model": state_dict}`` under the checkpoint file name SAM 2 releases for CONFIG,
   so that the user-facing path (``build_sam2_predictor``: config inferred from the file name,
   ``torch.load`` of the file, strict state-dict load) is the one that runs;
3. ``segment_video`` with that predictor behind a recording proxy (call sequence, argument types,
   shapes, dtypes and devices of what SAM 2 returns, time per call), in one session and in chunks;
4. the ``surgcalib segment`` command on the same recording and checkpoint, whose masks must equal (3)'s;
5. the adapter's error paths against the real package (checkpoint of another config, a file that is
   not a checkpoint, a config the package does not ship, a CUDA device where none is).

Every check raises on failure; the report (``--out``) is written only when all pass.

Set-up, in a venv of its own (never the project's ``.venv``: its torch is pinned at the 2.13.0 CPU
wheel, beside which PyPI's torchvision does not import). On this x86_64 machine with Python 3.11, pip
takes torch/torchvision from the local disk (a CUDA build, ~5.5 GB in the venv, runs on the CPU):

    python3 -m venv /tmp/sam2venv
    /tmp/sam2venv/bin/pip install torch==2.14.1 torchvision==0.29.1   # aarch64: torch==2.9.1 torchvision==0.24.1
    /tmp/sam2venv/bin/pip install wheel
    SAM2_BUILD_CUDA=0 /tmp/sam2venv/bin/pip install --no-build-isolation sam2==1.1.0
    /tmp/sam2venv/bin/pip install --no-deps -e .
    /tmp/sam2venv/bin/pip install roma scipy opencv-python-headless pyyaml typer tqdm numba matplotlib \
        plyfile trimesh pycollada pytest

(``--no-build-isolation``: the sdist's build requires torch, and an isolated build environment would
fetch another torch; ``SAM2_BUILD_CUDA=0`` skips its optional CUDA extension, which only fills small
holes in masks.)

Usage: ``nice -n 5 /tmp/sam2venv/bin/python benchmarks/sam2_check.py [--frames 6] [--size 320x256]
[--config configs/sam2.1/sam2.1_hiera_t.yaml] [--chunk 3] [--out benchmarks/results/sam2_check/adapter.md]``
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata as md
import json
import os
import platform
import re
import resource
import sys
import tempfile
import time
import warnings
from pathlib import Path

SETUP = __doc__[__doc__.index("Set-up,"):__doc__.index("Usage:")]


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("torch", "torchvision", "sam2", "hydra-core", "iopath", "numpy", "opencv-python-headless", "surgcalib"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _load() -> str:
    return "load average " + " / ".join(f"{x:.2f}" for x in os.getloadavg()) + " (1/5/15 min)"


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _desc(x) -> str:
    """Type, shape, dtype and device of an argument or a return value."""
    import numpy as np
    import torch

    if isinstance(x, torch.Tensor):
        return f"torch.Tensor{list(x.shape)} {str(x.dtype).replace('torch.', '')} on {x.device}"
    if isinstance(x, np.ndarray):
        return f"numpy{list(x.shape)} {x.dtype}"
    return type(x).__name__


class RecordingPredictor:
    """Passes every call to the real SAM2VideoPredictor and records what went in and came out."""

    def __init__(self, inner):
        self.inner = inner
        self.log: list[dict] = []

    def init_state(self, *args, **kwargs):
        folder = kwargs.get("video_path", args[0] if args else None)
        names = sorted(os.listdir(folder))
        t, c = time.perf_counter(), _cpu()
        state = self.inner.init_state(*args, **kwargs)
        imgs = state["images"]
        self.log.append({"call": "init_state", "kwargs": {k: _desc(v) for k, v in kwargs.items()},
                         "offload_video_to_cpu": kwargs.get("offload_video_to_cpu"),
                         "files": names, "num_frames": state["num_frames"],
                         "video_hw": [state["video_height"], state["video_width"]],
                         "images": _desc(imgs), "device": str(state["device"]),
                         "wall_s": time.perf_counter() - t, "cpu_s": _cpu() - c})
        return state

    def add_new_points_or_box(self, *args, **kwargs):
        t, c = time.perf_counter(), _cpu()
        frame_idx, obj_ids, masks = self.inner.add_new_points_or_box(*args, **kwargs)
        self.log.append({"call": "add_new_points_or_box", "frame_idx": kwargs["frame_idx"], "obj_id": kwargs["obj_id"],
                         "points": _desc(kwargs["points"]), "labels": _desc(kwargs["labels"]),
                         "n_pos": int((kwargs["labels"] == 1).sum()), "n_neg": int((kwargs["labels"] == 0).sum()),
                         "returned": [int(frame_idx), [int(o) for o in obj_ids], _desc(masks)],
                         "wall_s": time.perf_counter() - t, "cpu_s": _cpu() - c})
        return frame_idx, obj_ids, masks

    def propagate_in_video(self, state, *args, **kwargs):
        entry = {"call": "propagate_in_video", "start_frame_idx": kwargs.get("start_frame_idx"),
                 "reverse": kwargs.get("reverse", False), "frames": [], "logits": set(), "wall_s": [], "cpu_s": []}
        self.log.append(entry)
        t, c = time.perf_counter(), _cpu()
        for f, obj_ids, logits in self.inner.propagate_in_video(state, *args, **kwargs):
            entry["wall_s"].append(time.perf_counter() - t)
            entry["cpu_s"].append(_cpu() - c)
            entry["frames"].append(int(f))
            entry["obj_ids"] = [int(o) for o in obj_ids]
            entry["logits"].add(_desc(logits))
            yield f, obj_ids, logits
            t, c = time.perf_counter(), _cpu()


def _read_masks(folder: Path, n: int):
    import cv2

    return [cv2.imread(str(folder / f"frame{i}.png"), cv2.IMREAD_UNCHANGED) for i in range(n)]


def _check_masks(masks, size, what: str) -> None:
    import numpy as np

    for i, m in enumerate(masks):
        assert m is not None, f"{what}: frame{i}.png missing"
        assert m.dtype == np.uint8 and m.shape == (size[1], size[0]), f"{what}: frame{i}.png is {m.dtype} {m.shape}"
        assert set(np.unique(m)) <= {0, 1, 3}, f"{what}: frame{i}.png has values {np.unique(m)}"


def _expect_error(fn, exc_type, text: str) -> str:
    try:
        fn()
    except exc_type as exc:
        assert text in str(exc), f"expected {text!r} in {exc}"
        return f"{type(exc).__name__}: {str(exc)[:160]}{'...' if len(str(exc)) > 160 else ''}"
    raise AssertionError(f"expected {exc_type.__name__} ({text})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--size", default="320x256", help="WxH of the twin recording")
    ap.add_argument("--seed", type=int, default=0, help="twin recording seed")
    ap.add_argument("--config", default="configs/sam2.1/sam2.1_hiera_t.yaml", help="SAM 2 packaged config")
    ap.add_argument("--chunk", type=int, default=3, help="chunk length of the chunked run (0 = skip it)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--out", type=Path, default=None, help="write the report here (markdown)")
    args = ap.parse_args()

    try:
        import sam2.build_sam
        import sam2.sam2_video_predictor  # noqa: F401
    except Exception as exc:
        print(f"sam2 is not importable here ({type(exc).__name__}: {exc}).\n\n{SETUP}", file=sys.stderr)
        sys.exit(2)

    import numpy as np
    import torch
    from sam2.build_sam import HF_MODEL_ID_TO_FILENAMES, build_sam2_video_predictor
    from typer.testing import CliRunner

    from surgcalib.cli import load_commands
    from surgcalib.data import load_recording
    from surgcalib.data.synth import write_twin
    from surgcalib.errors import ConfigError, SurgcalibError
    from surgcalib.perception.sam2 import (
        build_sam2_predictor,
        packaged_configs,
        resolve_model_cfg,
        segment_video,
    )

    torch.set_num_threads(args.threads)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    started = datetime.datetime.now(datetime.timezone.utc)
    load_before = _load()
    timings: dict[str, tuple[float, float]] = {}
    caught: list[str] = []

    with tempfile.TemporaryDirectory(prefix="sam2_check_") as tmp_s:
        tmp = Path(tmp_s)
        # 1. twin recording
        t, c = time.perf_counter(), _cpu()
        write_twin(tmp / "data", videos=[0], frames=args.frames, size=size, seed=args.seed,
                   progress=False)
        timings["twin recording"] = (time.perf_counter() - t, _cpu() - c)
        rec = load_recording(tmp / "data", 0, size=None)
        assert rec.raw_size == size, rec.raw_size

        # 2. SAM 2's checkpoint-less build, saved under the released checkpoint name for the config
        names = {cfg: ckpt for cfg, ckpt in HF_MODEL_ID_TO_FILENAMES.values()}
        cfg = resolve_model_cfg(args.config, "x.pt")
        assert cfg in names, f"{cfg}: no released checkpoint name in sam2's table"
        torch.manual_seed(0)
        t, c = time.perf_counter(), _cpu()
        ref = build_sam2_video_predictor(cfg, None, device="cpu")
        timings["build from config (random weights)"] = (time.perf_counter() - t, _cpu() - c)
        n_params = sum(p.numel() for p in ref.parameters())
        ckpt = tmp / names[cfg]
        torch.save({"model": ref.state_dict()}, ckpt)
        ckpt_mb = ckpt.stat().st_size / 1e6

        # 3a. the Python API, one session, behind the recording proxy
        t, c = time.perf_counter(), _cpu()
        with warnings.catch_warnings(record=True) as wlist:
            warnings.simplefilter("always")
            real = build_sam2_predictor(ckpt, None, "cpu")
        timings["build_sam2_predictor (config from name + checkpoint load)"] = (time.perf_counter() - t, _cpu() - c)
        sd_ref, sd = ref.state_dict(), real.state_dict()
        assert sd.keys() == sd_ref.keys() and all(torch.equal(sd[k], sd_ref[k]) for k in sd), "checkpoint not loaded"
        assert type(real).__name__ == "SAM2VideoPredictor" and str(real.device) == "cpu"
        del ref, sd_ref, sd
        spy = RecordingPredictor(real)
        t, c = time.perf_counter(), _cpu()
        with warnings.catch_warnings(record=True) as wlist2:
            warnings.simplefilter("always")
            res = segment_video(spy, rec.iter_frames(), rec.kp_left, tmp / "api", progress=False)
        timings[f"segment_video, one session ({args.frames} frames)"] = (time.perf_counter() - t, _cpu() - c)
        caught += sorted({str(w.message).strip().splitlines()[0] for w in list(wlist) + list(wlist2)})
        api_masks = _read_masks(res.masks_dir, args.frames)
        _check_masks(api_masks, size, "API run")
        inits = [e for e in spy.log if e["call"] == "init_state"]
        adds = [e for e in spy.log if e["call"] == "add_new_points_or_box"]
        props = [e for e in spy.log if e["call"] == "propagate_in_video"]
        assert [e["call"] for e in spy.log] == ["init_state"] + ["add_new_points_or_box"] * len(adds) + \
            ["propagate_in_video"] * len(props)
        assert inits[0]["files"] == [f"{k:05d}.jpg" for k in range(args.frames)] and inits[0]["num_frames"] == args.frames
        assert inits[0]["video_hw"] == [size[1], size[0]]
        start = min(e["frame_idx"] for e in adds)
        assert [(e["start_frame_idx"], e["reverse"]) for e in props] == [(start, False)] + ([(start, True)] if start else [])
        assert props[0]["frames"] == list(range(start, args.frames))
        assert sorted(set().union(*[e["frames"] for e in props])) == list(range(args.frames))
        assert sorted({e["obj_id"] for e in adds}) == [1, 3], "both arms of the twin must be prompted"
        assert all(e["obj_ids"] == [int(o) for o in props[0]["obj_ids"]] for e in props)
        want_logits = f"torch.Tensor[2, 1, {size[1]}, {size[0]}] float32 on cpu"
        assert all(e["logits"] == {want_logits} for e in props), [e["logits"] for e in props]
        seg_json = json.loads((tmp / "api" / "segment.json").read_text())
        assert seg_json["n_frames"] == args.frames

        # 4. the surgcalib segment command, same checkpoint: the same masks
        app = load_commands()
        t, c = time.perf_counter(), _cpu()
        r = CliRunner().invoke(app, ["segment", str(tmp / "data"), "--video", "0", "--checkpoint", str(ckpt),
                                     "--device", "cpu", "--out", str(tmp / "cli"), "--no-progress"])
        timings[f"surgcalib segment command ({args.frames} frames)"] = (time.perf_counter() - t, _cpu() - c)
        assert r.exit_code == 0, r.output + repr(r.exception)
        found = re.findall(r"wrote \d+ masks[^\r\n]*", r.output)
        assert found, f"no 'wrote N masks' line in the command's output: {r.output[-2000:]!r}"
        cli_line = found[-1]
        cli_masks = _read_masks(tmp / "cli" / "000000" / "masks_left", args.frames)
        _check_masks(cli_masks, size, "CLI run")
        same = all(np.array_equal(a, b) for a, b in zip(api_masks, cli_masks))
        assert same, "the segment command's masks differ from the API run's (same weights, same frames)"

        # 3b. chunked sessions
        chunk_log = None
        if args.chunk:
            spy_c = RecordingPredictor(real)
            t, c = time.perf_counter(), _cpu()
            res_c = segment_video(spy_c, rec.iter_frames(), rec.kp_left, tmp / "chunked", progress=False,
                                  chunk=args.chunk)
            timings[f"segment_video, chunk {args.chunk} ({args.frames} frames)"] = (time.perf_counter() - t, _cpu() - c)
            _check_masks(_read_masks(res_c.masks_dir, args.frames), size, "chunked run")
            sessions = [e for e in spy_c.log if e["call"] == "init_state"]
            want = [min(args.chunk, args.frames - a) for a in range(0, args.frames, args.chunk)]
            assert [e["num_frames"] for e in sessions] == want, [e["num_frames"] for e in sessions]
            assert all(e["files"] == [f"{k:05d}.jpg" for k in range(e["num_frames"])] for e in sessions)
            chunk_log = (want, sorted({p.frame for p in res_c.prompts}))

        # 5. error paths against the real package
        errors = []
        others = [k for k in names if k != cfg and k.startswith("configs/sam2.1/")]
        wrong = tmp / "wrong" / names[cfg]
        wrong.parent.mkdir()
        wrong.write_bytes(ckpt.read_bytes())
        errors.append((f"checkpoint of {cfg} with --model-cfg {others[0]}", _expect_error(
            lambda: build_sam2_predictor(wrong, others[0], "cpu"), SurgcalibError, "does --model-cfg match")))
        junk = tmp / "junk" / names[cfg]
        junk.parent.mkdir()
        junk.write_bytes(b"not a checkpoint")
        errors.append(("a file that is not a checkpoint", _expect_error(
            lambda: build_sam2_predictor(junk, None, "cpu"), SurgcalibError, "Is it a SAM 2 checkpoint")))
        errors.append(("--model-cfg configs/sam2.1/sam2.1_hiera_xl.yaml", _expect_error(
            lambda: build_sam2_predictor(ckpt, "configs/sam2.1/sam2.1_hiera_xl.yaml", "cpu"), ConfigError,
            "not one the installed sam2 package ships")))
        errors.append(("checkpoint named my_model.pt, no --model-cfg", _expect_error(
            lambda: resolve_model_cfg(None, "my_model.pt"), ConfigError, "cannot tell the SAM 2 config")))
        if not torch.cuda.is_available():
            errors.append(("--device cuda without a usable CUDA device", _expect_error(
                lambda: build_sam2_predictor(ckpt, None, "cuda"), ConfigError, "no usable CUDA device")))
        n_configs = len(packaged_configs())

    load_after = _load()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    fwd = props[0]
    per_frame = [w for f, w in zip(fwd["frames"], fwd["wall_s"]) if f != start]
    per_frame_cpu = [c for f, c in zip(fwd["frames"], fwd["cpu_s"]) if f != start]
    v = _versions()

    lines = [
        "# SAM 2 adapter check against the real SAM 2 code (random weights)",
        "",
        f"Command: `nice -n 5 /tmp/sam2venv/bin/python benchmarks/sam2_check.py --frames {args.frames} "
        f"--size {args.size} --seed {args.seed} --config {args.config} --chunk {args.chunk}"
        + (f" --out {args.out}" if args.out else "") + "` (set-up: the script's docstring)  ",
        f"Date: {started:%Y-%m-%d %H:%M} UTC  ",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores shared with other jobs, no GPU; "
        f"torch on CPU with {args.threads} threads  ",
        f"Load: before {load_before}; after {load_after}  ",
        "Versions: " + ", ".join(f"{k} {val}" for k, val in v.items()),
        "",
        "All checks below passed (the script raises on the first that fails and then writes no report).",
        "The weights are random, so the masks are meaningless: what is verified is the code path.",
        "",
        "## What ran",
        "",
        f"- Twin recording: 1 video, {args.frames} frames, {size[0]}x{size[1]} (`write_twin`, seed {args.seed}).",
        f"- Model: `build_sam2_video_predictor('{cfg}', None, device='cpu')` (SAM 2's own checkpoint-less "
        f"build, `torch.manual_seed(0)`): {type(real).__name__}, {n_params / 1e6:.1f} M parameters, "
        f"image size {real.image_size}; saved as `{{'model': state_dict}}` to `{names[cfg]}` ({ckpt_mb:.0f} MB).",
        f"- `build_sam2_predictor(checkpoint, None, 'cpu')` inferred `{cfg}` from the file name, checked it "
        f"against the {n_configs} model configs the package ships, and loaded the file: every tensor of the "
        "built model equals the saved one.",
        "- `segment_video` through a proxy that records every call to the real predictor:",
        f"  - `init_state({', '.join(f'{k}={val}' for k, val in inits[0]['kwargs'].items())})`: folder "
        f"`{inits[0]['files'][0]}` .. `{inits[0]['files'][-1]}`, num_frames {inits[0]['num_frames']}, video "
        f"{inits[0]['video_hw'][1]}x{inits[0]['video_hw'][0]}, frames held as {inits[0]['images']}, "
        f"compute device {inits[0]['device']}.",
    ]
    for e in adds:
        lines.append(f"  - `add_new_points_or_box(frame_idx={e['frame_idx']}, obj_id={e['obj_id']}, points="
                     f"{e['points']}, labels={e['labels']})` ({e['n_pos']} positive, {e['n_neg']} negative "
                     f"clicks) returned frame {e['returned'][0]}, obj_ids {e['returned'][1]}, {e['returned'][2]}.")
    for e in props:
        lines.append(f"  - `propagate_in_video(state, start_frame_idx={e['start_frame_idx']}, reverse={e['reverse']})` "
                     f"yielded frames {e['frames']}, obj_ids {e['obj_ids']}, logits {', '.join(sorted(e['logits']))}.")
    lines += [
        f"  - Written: `masks_left/frame0.png` .. `frame{args.frames - 1}.png`, uint8 {size[0]}x{size[1]}, values in "
        f"{{0, 1, 3}}, and `segment.json`; prompt frames {seg_json['prompt_frames']}; mean area per arm "
        + ", ".join(f"{a} {100 * f:.1f}%" for a, f in res.area_fraction.items())
        + f"; frames with no mask per arm {res.empty_frames} (random weights).",
        f"- `surgcalib segment DATA --video 0 --checkpoint {names[cfg]} --device cpu` (in-process, `CliRunner`): "
        f"`{cli_line}`; its {args.frames} masks equal the API run's pixel for pixel.",
    ]
    if chunk_log:
        lines.append(f"- `segment_video(..., chunk={args.chunk})`: sessions of {chunk_log[0]} frames, each "
                     f"`00000.jpg`.. in its own folder, prompt frames {chunk_log[1]} (video numbering); every frame "
                     "written.")
    lines += ["- Error paths against the real package:"]
    lines += [f"  - {what}: `{msg}`" for what, msg in errors]
    if caught:
        lines += ["- Warnings SAM 2 gave: " + "; ".join(f"`{w[:200]}`" for w in caught)]
    lines += [
        "",
        "## Timings (CPU, random weights; the machine was shared: see the load above)",
        "",
        "| step | wall s | CPU s (this process) |",
        "|---|---|---|",
    ]
    lines += [f"| {k} | {w:.1f} | {c:.1f} |" for k, (w, c) in timings.items()]
    lines += [
        f"| init_state ({args.frames} JPEGs -> 1024x1024 tensors, image encoder on frame 0) | "
        f"{inits[0]['wall_s']:.1f} | {inits[0]['cpu_s']:.1f} |",
        f"| add_new_points_or_box, mean of {len(adds)} | {np.mean([e['wall_s'] for e in adds]):.1f} | "
        f"{np.mean([e['cpu_s'] for e in adds]):.1f} |",
        f"| propagation, per tracked frame (mean of {len(per_frame)}, forward pass) | {np.mean(per_frame):.1f} | "
        f"{np.mean(per_frame_cpu):.1f} |",
        "",
        f"Peak resident memory of the process: {peak_mb:.0f} MB.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
