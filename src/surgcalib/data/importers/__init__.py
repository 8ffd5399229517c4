"""Importers: a lab's own recording (ROS bag, or video + CSV) as a SurgPose trajectory folder.

Modules: ``topics`` (dVRK/crtk topic names, the ``--topics`` file), ``messages`` (ROS messages to numpy),
``camera`` (the stereo pair from camera infos or a camera file), ``sync`` (pairing by stamp), ``source``
(what an importer read), ``assemble`` (pairing and the SurgPose files, written atomically),
``video_out`` (the videos), ``bag`` (:func:`import_bag`), ``table`` (:func:`import_csv`).
What is written and the CSV columns: ``docs/importing.md``.
"""

from surgcalib.data.importers.bag import import_bag
from surgcalib.data.importers.sync import PAIRING_MODES
from surgcalib.data.importers.table import import_csv
from surgcalib.data.importers.topics import CP_FRAMES

__all__ = ["CP_FRAMES", "PAIRING_MODES", "import_bag", "import_csv"]
