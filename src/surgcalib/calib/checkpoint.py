"""Checkpointed runs of a sequence of stages, so that ``--resume`` continues a killed calibration.

One file per arm, ``DIR/checkpoint/<arm>.pt`` (``torch.save`` of the arm's state object), rewritten
atomically after every stage (and inside a stage where it asks: every phase-1 epoch). A checkpoint records
the config and frames it was made with; resuming with others is refused, since the state would not match.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from surgcalib.dataclass_io import flatten
from surgcalib.errors import ConfigError
from surgcalib.io import atomic_path


def checkpoint_path(out: Path, arm: str) -> Path:
    return Path(out) / "checkpoint" / f"{arm}.pt"


class Checkpointer:
    """Saves and restores one arm's state; ``path`` None keeps nothing (no ``out`` folder)."""

    def __init__(self, path: Path | None, config: dict[str, Any], frames: list[int]) -> None:
        self.path, self.config, self.frames = path, config, list(frames)

    def load(self) -> Any | None:
        """The stored state, or None when there is none; refuses one made with another config or frames."""
        if self.path is None or not self.path.is_file():
            return None
        stored = torch.load(self.path, map_location="cpu", weights_only=False)
        if stored.get("config") != self.config:
            old, new = flatten(stored.get("config", {})), flatten(self.config)
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise ConfigError(f"{self.path}: checkpoint was made with a different config (fields {diff}); "
                              "rerun without --resume or with the same --config")
        if list(stored.get("frames", [])) != self.frames:
            raise ConfigError(f"{self.path}: checkpoint was made on different frames; rerun without --resume "
                              "or with the same --frames")
        return stored["state"]

    def save(self, state: Any) -> None:
        """Write ``state`` atomically (no-op without a path)."""
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.path) as tmp:
            torch.save({"config": self.config, "frames": self.frames, "state": state}, tmp)


def run_stages(stages: Sequence[tuple[str, Callable[[], None]]], done: list[str], save: Callable[[], None]) -> None:
    """Run each ``(name, fn)`` not yet in ``done`` in order, appending its name and saving after each."""
    for name, fn in stages:
        if name in done:
            continue
        fn()
        done.append(name)
        save()
