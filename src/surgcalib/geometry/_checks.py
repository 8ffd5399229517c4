"""Shape checks and numpy interop shared by the geometry modules (private).

Every public geometry function validates its arguments here, so the error messages read the same
everywhere: the argument name, the expected trailing shape and the shape that came.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import torch

from surgcalib.errors import ShapeError

F = TypeVar("F", bound=Callable[..., Any])


def check_shape(x: torch.Tensor, name: str, tail: Sequence[int | None], min_batch: int = 0) -> None:
    """Raise ShapeError unless ``x`` ends with the dims ``tail`` (None = any size).

    Args:
        x: tensor to check.
        name: argument name for the message.
        tail: expected trailing dims, e.g. ``(None, 3)`` for ``[..., N, 3]``.
        min_batch: number of leading dims required before ``tail`` (0: none needed).
    """
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor or numpy array, got {type(x).__name__}")
    want = "[..., " + ", ".join("N" if d is None else str(d) for d in tail) + "]"
    if x.ndim < len(tail) + min_batch:
        raise ShapeError(f"{name}: expected shape {want}, got {list(x.shape)}")
    for d, s in zip(tail, x.shape[x.ndim - len(tail):]):
        if d is not None and d != s:
            raise ShapeError(f"{name}: expected shape {want}, got {list(x.shape)}")


def _to_numpy(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().numpy()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(obj, **{f.name: _to_numpy(getattr(obj, f.name))
                                           for f in dataclasses.fields(obj) if f.init})
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return type(obj)(*(_to_numpy(v) for v in obj))
    if isinstance(obj, tuple):
        return tuple(_to_numpy(v) for v in obj)
    return obj


def numpy_interop(fn: F) -> F:
    """Let a torch function take numpy arrays too.

    numpy array arguments become tensors with the dtype and device of the first torch tensor argument
    (float64 on the CPU when there is none; bool arrays stay bool, every other array becomes float).
    When no argument was a torch tensor and at least one was a numpy array, tensor results come back
    as numpy arrays (also inside named tuples and dataclasses), so numpy callers stay in numpy.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        values = list(args) + list(kwargs.values())
        ref = next((v for v in values if isinstance(v, torch.Tensor)), None)
        any_np = any(isinstance(v, np.ndarray) for v in values)
        if not any_np:
            return fn(*args, **kwargs)
        dtype = ref.dtype if ref is not None and ref.is_floating_point() else torch.float64
        device = ref.device if ref is not None else torch.device("cpu")

        def conv(v: Any) -> Any:
            if not isinstance(v, np.ndarray):
                return v
            t = torch.from_numpy(np.ascontiguousarray(v))
            return t.to(device=device, dtype=torch.bool if t.dtype == torch.bool else dtype)

        out = fn(*(conv(a) for a in args), **{k: conv(v) for k, v in kwargs.items()})
        return _to_numpy(out) if ref is None else out

    return wrapper  # type: ignore[return-value]
