"""Image frames of a recording, decoded on demand: an MP4 file or a folder of ``frame{N}.png``.

Nothing here holds a whole video: frames are decoded when asked for (sequential reads do not seek),
resized/undistorted to the working size, and only the last few are kept (a small LRU cache).

Layouts searched, in this order, for side ``left`` / ``right`` of a trajectory folder ``V``
(extracted frames first because they are exact and randomly accessible):

1. ``V/regular/{side}/frame{N}.png``      (the dataset's frame extractor, per video type)
2. ``V/{side}/frame{N}.png``
3. ``V/{side}_frames/frame{N}.png``
4. ``V/regular/{side}_video.mp4``         (the released videos)
5. ``V/{side}_video.mp4``

``N`` starts at 0, without zero padding (``frame0.png``); zero-padded names (``frame000.png``) are also
read. ``.jpg`` frames are accepted in the folder layouts. A layout that exists but cannot be used (a
frame folder with gaps, say only the labelled frames extracted) gives way to the next one, and
:func:`open_frames` says which it skipped and why.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from surgcalib.errors import DataError

_FRAME_RE = re.compile(r"^frame(\d+)\.(png|jpg|jpeg)$", re.IGNORECASE)

#: A transform applied to every decoded RGB frame (resize, undistort) before caching.
FrameTransform = Callable[[np.ndarray], np.ndarray]


class FrameSource(ABC):
    """Random access to one camera's frames; subclasses decode from a video or a folder.

    Attributes:
        path: the video file or the frame folder.
        n_frames: number of frames it holds.
        size: ``(width, height)`` of the decoded (raw) frames.
    """

    path: Path
    n_frames: int
    size: tuple[int, int]

    def __init__(self, transform: FrameTransform | None = None, cache_size: int = 4) -> None:
        self._transform = transform
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_size = cache_size

    def set_transform(self, transform: FrameTransform | None) -> None:
        """Set the per-frame transform and clear the cache."""
        self._transform = transform
        self._cache.clear()

    def frame(self, n: int) -> np.ndarray:
        """Frame ``n`` as ``uint8 [H, W, 3]`` RGB, after the transform.

        Raises:
            DataError: ``n`` out of range, or the frame cannot be decoded (names file and frame).
        """
        if not 0 <= n < self.n_frames:
            raise DataError(f"{self.path}: frame {n} out of range (0..{self.n_frames - 1})")
        cached = self._cache.get(n)
        if cached is not None:
            self._cache.move_to_end(n)
            return cached
        img = self._decode(n)
        if img.shape[1] != self.size[0] or img.shape[0] != self.size[1]:
            raise DataError(f"{self.path}: frame {n} is {img.shape[1]}x{img.shape[0]}, expected "
                            f"{self.size[0]}x{self.size[1]}")
        if self._transform is not None:
            img = self._transform(img)
        img.setflags(write=False)
        self._cache[n] = img
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return img

    @abstractmethod
    def _decode(self, n: int) -> np.ndarray:
        """Decode raw frame ``n`` as RGB ``uint8 [H, W, 3]``."""

    def close(self) -> None:
        """Release file handles (reopened on the next access)."""
        self._cache.clear()


class VideoSource(FrameSource):
    """Frames decoded from a video file with ``cv2.VideoCapture`` (opened lazily)."""

    def __init__(self, path: Path, transform: FrameTransform | None = None, cache_size: int = 4) -> None:
        super().__init__(transform, cache_size)
        self.path = path
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise DataError(f"{path}: cannot open video (truncated, not a video, or a codec OpenCV lacks)")
        self.n_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        self.fps = float(cap.get(cv2.CAP_PROP_FPS))
        cap.release()
        if self.n_frames <= 0:
            raise DataError(f"{path}: video reports no frames")
        self._cap: cv2.VideoCapture | None = None
        self._next = 0  # index of the frame the next read() returns

    def _decode(self, n: int) -> np.ndarray:
        if self._cap is None:
            self._cap = cv2.VideoCapture(str(self.path))
            self._next = 0
        if n != self._next:
            if 0 < n - self._next <= 32:  # short skip forward: grabbing is cheaper and exact
                while self._next < n and self._cap.grab():
                    self._next += 1
            else:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, n)
                self._next = n
        ok, bgr = self._cap.read() if self._next == n else (False, None)
        if not ok or bgr is None:
            self._next = -1
            raise DataError(f"{self.path}: cannot decode frame {n} of {self.n_frames} (truncated or corrupt video)")
        self._next = n + 1
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def __getstate__(self) -> dict:
        """Picklable (e.g. for data-loader workers): the capture handle is reopened on first use."""
        state = dict(self.__dict__)
        state["_cap"] = None
        state["_next"] = 0
        return state

    def check_last_frame(self) -> None:
        """Decode the last frame the header claims; :class:`DataError` if the file is cut short."""
        self.frame(self.n_frames - 1)

    def close(self) -> None:
        super().close()
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class FolderSource(FrameSource):
    """Frames read from ``frame{N}.png`` files in a folder (must be ``0..N-1`` with no gap)."""

    def __init__(self, path: Path, transform: FrameTransform | None = None, cache_size: int = 4) -> None:
        super().__init__(transform, cache_size)
        self.path = path
        files: dict[int, Path] = {}
        for entry in path.iterdir():
            m = _FRAME_RE.match(entry.name)
            if m:
                files[int(m.group(1))] = entry
        if not files:
            raise DataError(f"{path}: no frame{{N}}.png files")
        self.n_frames = max(files) + 1
        if len(files) != self.n_frames:
            missing = next(i for i in range(self.n_frames) if i not in files)
            raise DataError(f"{path}: frame{missing}.png is missing (expected frames 0..{self.n_frames - 1})")
        self._files = files
        first = cv2.imread(str(files[0]), cv2.IMREAD_COLOR)
        if first is None:
            raise DataError(f"{files[0]}: cannot read image")
        self.size = (first.shape[1], first.shape[0])

    def _decode(self, n: int) -> np.ndarray:
        bgr = cv2.imread(str(self._files[n]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DataError(f"{self._files[n]}: cannot read image (frame {n})")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def find_frames(folder: Path, side: str) -> list[Path]:
    """Every existing frame source of ``side`` in ``folder``, in the order of the module docstring."""
    found = []
    for sub in (f"regular/{side}", side, f"{side}_frames"):
        cand = folder / sub
        if cand.is_dir() and any(_FRAME_RE.match(p.name) for p in cand.iterdir()):
            found.append(cand)
    for sub in (f"regular/{side}_video.mp4", f"{side}_video.mp4"):
        cand = folder / sub
        if cand.is_file():
            found.append(cand)
    return found


def open_frames(folder: Path, side: str, transform: FrameTransform | None = None) -> tuple[FrameSource, list[str]]:
    """Open ``side``'s frames of a trajectory folder: the first layout of the module docstring that opens,
    and one sentence per layout skipped before it.

    Raises:
        DataError: no layout exists (the message lists what was looked for), or none opens (the first
            one's error, with the others').
    """
    found = find_frames(folder, side)
    if not found:
        raise DataError(f"{folder}: no {side} frames: expected regular/{side}_video.mp4, {side}_video.mp4 or "
                        f"a frame{{N}}.png folder regular/{side}/, {side}/ or {side}_frames/")
    errors: list[str] = []
    for path in found:
        try:
            src = FolderSource(path, transform) if path.is_dir() else VideoSource(path, transform)
        except DataError as exc:
            errors.append(str(exc))
            continue
        return src, [f"{side} frames: skipped {e}" for e in errors]
    raise DataError(errors[0] + "".join(f"; and {e}" for e in errors[1:]))
