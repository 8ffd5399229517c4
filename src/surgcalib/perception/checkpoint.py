"""The resumable part of a training run: weights, optimiser, schedule and random states, as one dict.

Both training stages (the main network and the tip refiner) write it into their checkpoint files with
their own progress fields beside it, and restore it to continue exactly where a run stopped.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def training_state(model: torch.nn.Module, opt: torch.optim.Optimizer, sched: Any,
                   rng: np.random.Generator) -> dict[str, Any]:
    """The state dicts and random states (``model``, ``optimizer``, ``scheduler``, ``numpy_rng``, ``torch_rng``)."""
    return {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
            "numpy_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state()}


def restore_training_state(ck: dict[str, Any], model: torch.nn.Module, opt: torch.optim.Optimizer, sched: Any,
                           rng: np.random.Generator) -> None:
    """Load what :func:`training_state` stored into the given objects (and torch's global generator)."""
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    sched.load_state_dict(ck["scheduler"])
    rng.bit_generator.state = ck["numpy_rng"]
    torch.set_rng_state(ck["torch_rng"])
