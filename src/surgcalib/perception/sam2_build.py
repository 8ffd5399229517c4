"""Building a user's SAM 2 video predictor from its packaged config and a local checkpoint.

``sam2`` is imported only here, inside the functions: :mod:`~surgcalib.perception.sam2` talks to any object
with the ``SAM2VideoPredictor`` interface.
"""

from __future__ import annotations

from pathlib import Path

from surgcalib.errors import ConfigError, SurgcalibError


def _import_sam2():
    try:
        from sam2 import build_sam
    except Exception as exc:  # ImportError, or torchvision's operator errors at import time
        raise SurgcalibError(f"SAM 2 is not usable here ({type(exc).__name__}: {exc}). Install it with "
                             f"pip install 'surgcalib[sam2]' next to matching torch/torchvision builds "
                             f"(docs/perception.md, SAM 2).") from exc
    return build_sam


def packaged_configs() -> list[str]:
    """The model config names the installed ``sam2`` package ships (``configs/sam2.1/sam2.1_hiera_l.yaml``, ...).

    Raises:
        SurgcalibError: sam2 is not installed / not importable.
    """
    import importlib.resources

    _import_sam2()
    root = importlib.resources.files("sam2")
    out: list[str] = []

    def walk(node, prefix: str) -> None:
        for child in node.iterdir():
            name = f"{prefix}{child.name}"
            if child.is_dir():
                walk(child, name + "/")
            elif name.endswith(".yaml") and name.startswith("configs/") and "_training" not in name:
                out.append(name)

    walk(root / "configs", "configs/")
    return sorted(out)


def resolve_model_cfg(model_cfg: str | None, checkpoint: str | Path) -> str:
    """The SAM 2 config name for ``build_sam2_video_predictor``.

    ``None`` infers it from the checkpoint's file name as released by SAM 2 (``sam2.1_hiera_tiny.pt`` ->
    ``configs/sam2.1/sam2.1_hiera_t.yaml``, from the installed package's own table). A name is one of
    :func:`packaged_configs` (with or without ``.yaml``) or its file name alone (``sam2.1_hiera_t.yaml``).

    Raises:
        ConfigError: the config cannot be inferred or is not shipped by the installed ``sam2``.
        SurgcalibError: sam2 is not installed / not importable.
    """
    build_sam = _import_sam2()
    known = packaged_configs()
    if model_cfg is None:
        table = {ckpt: cfg for cfg, ckpt in getattr(build_sam, "HF_MODEL_ID_TO_FILENAMES", {}).values()}
        name = Path(checkpoint).name
        if name not in table:
            raise ConfigError(f"cannot tell the SAM 2 config from the checkpoint name {name!r} (released names: "
                              f"{sorted(table)}); give --model-cfg, one of {known}")
        model_cfg = table[name]
    cfg = model_cfg if model_cfg.endswith(".yaml") else model_cfg + ".yaml"
    if cfg in known:
        return cfg
    by_name = [k for k in known if k.rsplit("/", 1)[-1] == cfg]
    if len(by_name) == 1:
        return by_name[0]
    raise ConfigError(f"SAM 2 config {model_cfg!r} is not one the installed sam2 package ships; "
                      f"expected one of {known}")


def resolve_device(device: str) -> str:
    """``"auto"`` -> ``"cuda"`` when a CUDA device is usable, else ``"cpu"``; other names are checked.

    Raises:
        ConfigError: a CUDA device was asked for and none is usable.
    """
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: no usable CUDA device here (torch {torch.__version__}); "
                          "use --device cpu (much slower)")
    return device


def build_sam2_predictor(checkpoint: str | Path, model_cfg: str | None = None, device: str = "auto"):
    """Build SAM 2's video predictor from its config and a local checkpoint (no downloads).

    Args:
        checkpoint: a SAM 2 checkpoint file (a dict with the model's state under ``"model"``, as SAM 2
            releases them, or as written by ``torch.save({"model": predictor.state_dict()}, path)``).
        model_cfg: see :func:`resolve_model_cfg` (``None``: from the checkpoint's file name).
        device: see :func:`resolve_device`.

    Raises:
        ConfigError: the checkpoint is missing, the config unknown, or the device unusable.
        SurgcalibError: sam2 is not installed / not importable, or the checkpoint does not load into
            the config's model.
    """
    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise ConfigError(f"{checkpoint}: SAM 2 checkpoint not found (download one from the SAM 2 "
                          f"release page yourself; surgcalib never downloads weights)")
    build_sam = _import_sam2()
    cfg = resolve_model_cfg(model_cfg, checkpoint)
    device = resolve_device(device)
    try:
        return build_sam.build_sam2_video_predictor(cfg, str(checkpoint), device=device)
    except Exception as exc:  # torch.load's UnpicklingError, load_state_dict's RuntimeError, KeyError 'model'
        msg = str(exc).strip().splitlines()[0][:300] if str(exc).strip() else "(no message; see the log above)"
        raise SurgcalibError(f"SAM 2 could not build {cfg} from {checkpoint} on {device}: {type(exc).__name__}: "
                             f"{msg}. Is it a SAM 2 checkpoint, and does --model-cfg match it?") from exc
