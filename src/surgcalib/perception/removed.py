"""Options removed from the tip refiner's configs, for reading files saved while they existed.

Model files and training checkpoints store their configs in full, so files saved before the options in
``docs/decisions/0002-tip-refiner-options.md`` were removed still name them. Such a file loads where each
removed option has the value that did nothing (the only behaviour left); a file saved with one switched
on holds a refiner that cannot run without it and is rejected with a :class:`ConfigError` that says so.
"""

from __future__ import annotations

from typing import Any

from surgcalib.errors import ConfigError

#: removed ``TipRefinerConfig`` fields and the value under which they changed nothing
REFINER_OPTIONS: dict[str, Any] = {"orient": False, "other_mask": False}
#: removed ``RefineTrainConfig`` fields and that value (None: any; ``mask_swap`` acted only with ``other_mask``)
TRAINING_OPTIONS: dict[str, Any] = {"mirror": 0.0, "hard_share": 0.0, "mask_swap": None}


def drop_removed(data: dict[str, Any], removed: dict[str, Any], source: str, prefix: str, fix: str) -> dict[str, Any]:
    """``data`` without the ``removed`` keys it holds at their inert value; a :class:`ConfigError` naming
    ``source`` and the field (``prefix`` + key) for one set otherwise, ending with ``fix`` (what to do)."""
    out = dict(data)
    for key, inert in removed.items():
        if key not in out:
            continue
        value = out.pop(key)
        if inert is not None and value != inert:
            raise ConfigError(f"{source}: {prefix}{key} is {value!r}, an option that was removed "
                              f"(docs/decisions/0002-tip-refiner-options.md); {fix}")
    return out
