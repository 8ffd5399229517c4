"""What the benchmark pages say about the machine they ran on (imported by the scripts beside it).

The CPU model matters for comparing figures across machines: the default perception config, trained
with the same commands on two CPU models, gives jaw-tip figures 0.02 apart, with training losses that
differ from the first epoch (``results/perception/detector.md``).
"""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo``, else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> str:
    """E.g. ``2-core CPU (AMD EPYC), no GPU, Python 3.11.7``."""
    return f"{os.cpu_count()}-core CPU ({cpu_model()}), no GPU, Python {platform.python_version()}"
