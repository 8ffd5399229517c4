"""Evaluation: the paper's protocol (Tables I and II) and the reports a person reads.

- ``evaluate`` / ``compare``: one or several ``calibration.json`` applied to the reported kinematics of
  recordings with no refitting; ``metrics.json``, ``metrics.md``, plots, a frame strip. ``result``: the
  :class:`Evaluation` they return.
- ``tips``: per-frame tool-tip errors (2D px/mm, 3D with lateral/along-ray split, vs truth).
- ``oracle``: the best rigid transform given the truth (twin) and a calibration's error against it.
- ``ground_truth``: the twin's ``ground_truth.json``; ``paper``: the paper's numbers;
  ``report``: markdown tables (``format_comparison``); ``plots``: figures.
"""

from surgcalib.eval.evaluate import compare, evaluate, parse_videos
from surgcalib.eval.report import format_comparison, metrics_markdown
from surgcalib.eval.result import Evaluation
from surgcalib.eval.tips import TipErrors, summarize, tip_errors

__all__ = ["Evaluation", "TipErrors", "compare", "evaluate", "format_comparison", "metrics_markdown",
           "parse_videos", "summarize", "tip_errors"]
