"""One calibration's evaluation (:class:`Evaluation`): returned by :mod:`.evaluate`, read by :mod:`.report`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from surgcalib.eval.tips import TipErrors


@dataclass
class Evaluation:
    """The result of :func:`~.evaluate.evaluate` for one calibration.

    Attributes:
        name: label of the calibration (its method or file name).
        metrics: the ``metrics.json`` object.
        errors: arm -> video -> :class:`TipErrors` under the calibration.
        oracle_errors: the same under the oracle transform (twin), else empty.
        out: the folder written, or None.
    """

    name: str
    metrics: dict[str, Any]
    errors: dict[str, dict[int, TipErrors]]
    oracle_errors: dict[str, dict[int, TipErrors]] = field(default_factory=dict)
    out: Path | None = None
