"""The SurgCalib paper's own results on SurgPose (640x512), printed beside ours in ``metrics.md``.

Tables I and II of the paper (``../shared/seed/``): per video 0-4, per instrument; the paper's "left"
instrument is PSM3 and its "right" one PSM1 (``surgpose-format.md``). The abstract's overall means are
12.24 px / 2.06 mm (left), 11.33 px / 1.9 mm (right) in 2D and 5.98 mm / 4.75 mm in 3D.
"""

from __future__ import annotations

#: paper side of each arm
PAPER_SIDE = {"PSM3": "left", "PSM1": "right"}

#: Table I, 2D reprojection error: arm -> video -> (mean px, mean mm, median px, median mm)
TABLE_2D: dict[str, dict[int, tuple[float, float, float, float]]] = {
    "PSM3": {0: (9.74, 1.52, 9.45, 1.44), 1: (15.47, 2.33, 17.08, 2.44), 2: (15.04, 2.38, 12.94, 2.05),
             3: (8.64, 1.71, 8.57, 1.71), 4: (12.31, 2.44, 12.00, 2.42)},
    "PSM1": {0: (7.71, 1.49, 6.83, 1.29), 1: (10.33, 1.50, 9.84, 1.48), 2: (7.52, 1.41, 7.08, 1.34),
             3: (17.43, 2.90, 16.59, 2.63), 4: (13.65, 2.22, 11.98, 2.05)},
}

#: Table II, 3D error (mm): arm -> video -> (mean, median)
TABLE_3D: dict[str, dict[int, tuple[float, float]]] = {
    "PSM3": {0: (4.84, 4.75), 1: (5.46, 5.45), 2: (5.66, 5.65), 3: (7.22, 7.11), 4: (6.76, 6.75)},
    "PSM1": {0: (6.53, 6.53), 1: (4.51, 4.55), 2: (4.57, 4.57), 3: (4.19, 4.30), 4: (4.56, 4.71)},
}

#: the abstract's overall means: arm -> (2D px, 2D mm, 3D mm)
OVERALL: dict[str, tuple[float, float, float]] = {"PSM3": (12.24, 2.06, 5.98), "PSM1": (11.33, 1.9, 4.75)}
