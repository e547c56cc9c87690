"""
Frames from OpenCV's ``VideoCapture``: a video file or a capture device (ROS-free).

A frame grabber (an ultrasound machine's video output into a USB/PCIe capture card) is a
capture device: ``VideoSource(VideoConfig(device=0))``.  Frames are converted to mono8
(OpenCV's BGR -> grey, 0.299 R + 0.587 G + 0.114 B; a grey frame stays as it is) and cut to the
crop rectangle (the ultrasound image inside the machine's screen layout).
"""

from __future__ import annotations

from dataclasses import dataclass
import os
from typing import Optional

import cv2
import numpy as np


@dataclass(frozen=True)
class VideoConfig:
    """
    Where the frames come from and what is kept of them.

    Attributes
    ----------
    path : a video file ('' when ``device`` is given).
    device : capture device index (``/dev/videoN``), -1 = use ``path``.
    crop : (x, y, width, height) px of the image inside the frame; width 0 = the whole frame.
    at_end : 'stop' or 'loop' (a file; a device has no end).
    """

    path: str = ''
    device: int = -1
    crop: tuple[int, int, int, int] = (0, 0, 0, 0)
    at_end: str = 'stop'

    def __post_init__(self) -> None:
        if (self.device < 0) == (not self.path):
            if self.device < 0:
                raise ValueError('video_source: give a video file (path) or a capture device '
                                 'index (device >= 0)')
            raise ValueError(f'video_source: give either path ({self.path!r}) or device '
                             f'({self.device}), not both')
        if self.at_end not in ('stop', 'loop'):
            raise ValueError(f"video_source: at_end must be 'stop' or 'loop', got "
                             f'{self.at_end!r}')
        x, y, w, h = self.crop
        if min(x, y, w, h) < 0 or (w == 0) != (h == 0):
            raise ValueError(f'video_source: crop (x, y, width, height) = {list(self.crop)}: '
                             'non-negative, width and height both 0 (no crop) or both > 0')


class VideoSource:
    """Open a file or a device; ``read()`` gives mono8 frames, None at the end (``stop``)."""

    def __init__(self, config: VideoConfig) -> None:
        self.config = config
        if config.device >= 0:
            self._cap = cv2.VideoCapture(config.device)
            what = f'capture device {config.device} (/dev/video{config.device})'
        else:
            if not os.path.exists(config.path):
                raise ValueError(f'video_source: video file {config.path!r} does not exist')
            self._cap = cv2.VideoCapture(config.path)
            what = f'video file {config.path!r}'
        if not self._cap.isOpened():
            self._cap.release()
            raise ValueError(f'video_source: OpenCV cannot open {what}'
                             + ('' if config.device < 0 else ': no such device, or it is busy'))
        self.what = what
        self.fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.frames = 0
        self.loops = 0
        ok, first = self._cap.read()
        if not ok:
            self._cap.release()
            raise ValueError(f'video_source: {what} opened but gives no frame')
        self._first: Optional[np.ndarray] = first
        self.size = (first.shape[1], first.shape[0])
        x, y, w, h = config.crop
        if w and (x + w > self.size[0] or y + h > self.size[1]):
            self._cap.release()
            raise ValueError(f'video_source: crop {list(config.crop)} does not fit the '
                             f'{self.size[0]} x {self.size[1]} frames of {what}')

    def _convert(self, img: np.ndarray) -> np.ndarray:
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4
                               else cv2.COLOR_BGR2GRAY)
        x, y, w, h = self.config.crop
        if w:
            img = img[y:y + h, x:x + w]
        return np.ascontiguousarray(img)

    def read(self) -> Optional[np.ndarray]:
        """The next frame (mono8), or None at the end of a file with ``at_end: stop``."""
        if self._first is not None:
            img, self._first = self._first, None
        else:
            ok, img = self._cap.read()
            if not ok and self.config.device < 0 and self.config.at_end == 'loop' and \
                    self.frames:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                self.loops += 1
                ok, img = self._cap.read()
            if not ok:
                return None
        self.frames += 1
        return self._convert(img)

    def close(self) -> None:
        self._cap.release()
