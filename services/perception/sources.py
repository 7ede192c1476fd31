"""Camera sources: video files, image folders, RTSP/HTTP streams (OpenCV), the twin's camera.

Every frame carries a timestamp (ns) and its index. What a roadside camera does wrong is
detected and reported, never passed on silently:

* a **dropped** stream (a read fails) is reopened with exponential backoff (``backoff_s`` up to
  ``max_backoff_s``), up to ``max_reconnects`` times; files and folders simply end;
* a **frozen** stream (the encoder keeps sending the same picture) is detected by the mean
  absolute difference of consecutive frames, downscaled to 64x36 grey, staying under
  ``frozen_mad`` (0.02 grey levels) for ``frozen_frames`` frames; frozen frames are counted and
  not delivered, because a tracker fed the same picture again would report stopped cars. The
  threshold is near zero on purpose: an empty road is not a frozen camera, and on the two real
  clips in ../shared/data/video/ consecutive frames of a static scene still differ by 0.06 to
  0.25 grey levels (sensor noise), while a repeated decoded frame differs by exactly 0.

Timestamps: files and folders from the frame index and the frame rate (the container's, or
``fps``) after ``start_ns``, so a replay of a file gives the same times every run; live streams
from the wall clock when the frame was read; the twin from the simulation time.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

__all__ = ["Frame", "FolderSource", "SourceCounters", "SourceError", "VideoSource",
           "open_source"]

log = logging.getLogger("rampguide.perception.source")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


class SourceError(RuntimeError):
    """A source that cannot be opened at all; the message names it."""


@dataclasses.dataclass(frozen=True)
class Frame:
    index: int
    t_ns: int
    image: np.ndarray  # H x W x 3 uint8 BGR


@dataclasses.dataclass
class SourceCounters:
    frames: int = 0  # delivered
    read_failures: int = 0
    reconnects: int = 0
    frozen_frames: int = 0  # read but not delivered: the picture did not change
    frozen_events: int = 0
    bad_frames: int = 0  # empty or wrongly shaped pictures


class _FrozenDetector:
    def __init__(self, frozen_mad: float, frozen_frames: int) -> None:
        self.frozen_mad = frozen_mad
        self.frozen_frames = frozen_frames
        self.prev: np.ndarray | None = None
        self.same = 0

    def frozen(self, image: np.ndarray) -> bool:
        small = cv2.resize(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (64, 36),
                           interpolation=cv2.INTER_AREA).astype(np.float32)
        if self.prev is not None and float(np.mean(np.abs(small - self.prev))) < self.frozen_mad:
            self.same += 1
        else:
            self.same = 0
        self.prev = small
        return self.same >= self.frozen_frames


def _check_image(image) -> bool:
    return (isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[2] == 3
            and image.shape[0] >= 8 and image.shape[1] >= 8 and image.dtype == np.uint8)


class VideoSource:
    """A video file, or an RTSP/HTTP stream (any URI with '://'), through cv2.VideoCapture."""

    def __init__(self, uri: str, *, fps: float | None = None, start_ns: int = 0,
                 backoff_s: float = 0.5, max_backoff_s: float = 8.0,
                 max_reconnects: int | None = None, frozen_mad: float = 0.02,
                 frozen_frames: int = 25, sleep: Callable[[float], None] = time.sleep,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.uri = uri
        self.live = "://" in uri
        if not self.live and not Path(uri).is_file():
            raise SourceError(f"video {uri}: no such file")
        self.start_ns = start_ns
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.max_reconnects = max_reconnects
        self.sleep = sleep
        self.clock_ns = clock_ns
        self.counters = SourceCounters()
        self._frozen = _FrozenDetector(frozen_mad, frozen_frames)
        self._was_frozen = False
        self._cap = cv2.VideoCapture(uri)
        if not self._cap.isOpened():
            raise SourceError(f"video {uri}: cannot open")
        container_fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = float(fps) if fps else (container_fps if container_fps > 0 else 25.0)
        self._index = 0

    def _reopen(self) -> bool:
        delay = self.backoff_s
        while self.max_reconnects is None or self.counters.reconnects < self.max_reconnects:
            self.counters.reconnects += 1
            log.warning("camera source %s: read failed, reconnecting in %.1f s (attempt %d)",
                        self.uri, delay, self.counters.reconnects)
            self.sleep(delay)
            self._cap.release()
            self._cap = cv2.VideoCapture(self.uri)
            if self._cap.isOpened():
                return True
            delay = min(delay * 2.0, self.max_backoff_s)
        return False

    def read(self) -> Frame | None:
        """The next good frame, or None when the source has ended (or gave up reconnecting)."""
        while True:
            ok, image = self._cap.read()
            if not ok:
                if not self.live:
                    return None
                self.counters.read_failures += 1
                if not self._reopen():
                    log.error("camera source %s: gave up after %d reconnects", self.uri,
                              self.counters.reconnects)
                    return None
                continue
            if not _check_image(image):
                self.counters.bad_frames += 1
                continue
            index = self._index
            self._index += 1
            if self._frozen.frozen(image):
                self.counters.frozen_frames += 1
                if not self._was_frozen:
                    self.counters.frozen_events += 1
                    log.warning("camera source %s: frozen (the picture has not changed for "
                                "%d frames); frames are held back until it moves",
                                self.uri, self._frozen.frozen_frames)
                self._was_frozen = True
                continue
            if self._was_frozen:
                log.info("camera source %s: moving again", self.uri)
            self._was_frozen = False
            t_ns = (self.clock_ns() if self.live
                    else self.start_ns + round(index * 1e9 / self.fps))
            self.counters.frames += 1
            return Frame(index, t_ns, image)

    def __iter__(self) -> Iterator[Frame]:
        while (f := self.read()) is not None:
            yield f

    def close(self) -> None:
        self._cap.release()


class FolderSource:
    """An image folder, frames in file-name order at ``fps``."""

    def __init__(self, folder: str | Path, *, fps: float = 25.0, start_ns: int = 0) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise SourceError(f"image folder {folder}: not a folder")
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in
                            IMAGE_SUFFIXES)
        if not self.files:
            raise SourceError(f"image folder {folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
        if not fps > 0:
            raise SourceError(f"image folder {folder}: fps must be positive, not {fps}")
        self.fps = float(fps)
        self.start_ns = start_ns
        self.counters = SourceCounters()
        self._i = 0

    def read(self) -> Frame | None:
        while self._i < len(self.files):
            i = self._i
            self._i += 1
            image = cv2.imread(str(self.files[i]), cv2.IMREAD_COLOR)
            if not _check_image(image):
                self.counters.bad_frames += 1
                log.warning("image folder %s: %s is not a readable colour image; skipped",
                            self.folder, self.files[i].name)
                continue
            self.counters.frames += 1
            return Frame(i, self.start_ns + round(i * 1e9 / self.fps), image)
        return None

    def __iter__(self) -> Iterator[Frame]:
        while (f := self.read()) is not None:
            yield f

    def close(self) -> None:
        pass


def open_source(spec: str, *, fps: float | None = None, start_ns: int = 0, **kw):
    """A folder path -> FolderSource; a file path or a URI -> VideoSource."""
    if "://" not in spec and Path(spec).is_dir():
        return FolderSource(spec, fps=fps or 25.0, start_ns=start_ns)
    return VideoSource(spec, fps=fps, start_ns=start_ns, **kw)
