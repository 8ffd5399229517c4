"""Atomic checkpoints of a calibration run, so that ``--resume`` continues a killed run.

One file per arm, ``DIR/checkpoint/<arm>.pt`` (``torch.save`` of plain tensors, arrays and dicts),
rewritten atomically (temporary file + ``os.replace``) after the PnP initialisation, after every
phase-1 epoch, after phase 2 and after the hand-eye fit. A checkpoint records the config it was made
with; resuming with a different config is refused, since the stored state would not match it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from surgcalib.errors import ConfigError
from surgcalib.io import atomic_path

STAGES = ("init", "phase1", "phase2", "done")


def checkpoint_path(out: Path, arm: str) -> Path:
    return Path(out) / "checkpoint" / f"{arm}.pt"


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` (must hold ``"stage"`` in :data:`STAGES`) atomically."""
    if state.get("stage") not in STAGES:
        raise ValueError(f"checkpoint stage must be one of {STAGES}, got {state.get('stage')!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path, config: dict[str, Any], frames: list[int]) -> dict[str, Any] | None:
    """The stored state, or None when there is none; refuses one made with another config or frames."""
    if not path.is_file():
        return None
    state = torch.load(path, map_location="cpu", weights_only=False)
    if state.get("config") != config:
        diff = sorted(k for k in set(config) | set(state.get("config", {}))
                      if config.get(k) != state.get("config", {}).get(k))
        raise ConfigError(f"{path}: checkpoint was made with a different config (fields {diff}); "
                          "rerun without --resume or with the same --config")
    if list(state.get("frames", [])) != list(frames):
        raise ConfigError(f"{path}: checkpoint was made on different frames; rerun without --resume "
                          "or with the same --frames")
    return state
