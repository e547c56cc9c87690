"""
Validation and mono8 normalisation of raw image buffers, and OpenCV file sources.

ROS-free: works on the fields of a ``sensor_msgs/Image`` (rclpy message or rosbags dataclass
alike), so the ingestion node and the bag CLI share one implementation.
"""

from dataclasses import dataclass
import glob
import os
from typing import Optional

import cv2
import numpy as np

# encoding -> (channels, bytes per channel)
ENCODINGS: dict[str, tuple[int, int]] = {
    'mono8': (1, 1), '8UC1': (1, 1),
    'mono16': (1, 2), '16UC1': (1, 2),
    'rgb8': (3, 1), 'bgr8': (3, 1), '8UC3': (3, 1),
    'rgba8': (4, 1), 'bgra8': (4, 1), '8UC4': (4, 1),
}
MAX_SIDE = 8192
IMAGE_EXTENSIONS = ('.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff', '.pgm')


def decode_image(width: int, height: int, step: int, encoding: str, data: object,
                 is_bigendian: int = 0) -> np.ndarray:
    """
    Validate a raw image buffer and convert it to mono8.

    Parameters
    ----------
    width, height : int
        Image size (px), 1..8192.
    step : int
        Row length in bytes, >= width * channels * bytes per channel.
    encoding : str
        One of ``ENCODINGS`` (mono8, mono16, rgb8, bgr8, rgba8, bgra8, 8UC1/3/4, 16UC1).
    data : bytes-like or uint8 array
        At least ``step * height`` bytes.
    is_bigendian : int
        Byte order of 16-bit data.

    Returns
    -------
    ndarray, uint8, shape (height, width)
        The gray image (a zero-copy view for mono8 with step == width). mono16 is scaled by
        1/256 (the high byte); colour is converted with OpenCV's luma weights.

    Raises
    ------
    ValueError
        Naming the bad field: width, height, step, encoding or data length.

    """
    if encoding not in ENCODINGS:
        raise ValueError(f'unsupported encoding {encoding!r} (supported: '
                         f'{", ".join(sorted(ENCODINGS))})')
    w, h, s = int(width), int(height), int(step)
    if not 1 <= w <= MAX_SIDE:
        raise ValueError(f'width {w} out of range [1, {MAX_SIDE}]')
    if not 1 <= h <= MAX_SIDE:
        raise ValueError(f'height {h} out of range [1, {MAX_SIDE}]')
    ch, depth = ENCODINGS[encoding]
    row = w * ch * depth
    if s < row:
        raise ValueError(f'step {s} < width * bytes per pixel = {row} for {encoding}')
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) \
        else data.reshape(-1).view(np.uint8)
    if buf.size < s * h:
        raise ValueError(f'data length {buf.size} < step * height = {s * h}')
    rows = buf[:s * h].reshape(h, s)[:, :row]
    if depth == 2:
        dt = np.dtype('>u2' if is_bigendian else '<u2')
        px = np.ascontiguousarray(rows).view(dt).reshape(h, w)
        return (px >> 8).astype(np.uint8)
    if ch == 1:
        return rows
    img = np.ascontiguousarray(rows).reshape(h, w, ch)
    code = {
        'rgb8': cv2.COLOR_RGB2GRAY, 'bgr8': cv2.COLOR_BGR2GRAY, '8UC3': cv2.COLOR_BGR2GRAY,
        'rgba8': cv2.COLOR_RGBA2GRAY, 'bgra8': cv2.COLOR_BGRA2GRAY, '8UC4': cv2.COLOR_BGRA2GRAY,
    }[encoding]
    return cv2.cvtColor(img, code)


def to_mono8(img: np.ndarray) -> np.ndarray:
    """Convert an OpenCV image (gray, BGR or BGRA, 8 or 16 bit) to mono8, shape (H, W)."""
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        raise ValueError(f'unsupported image dtype {img.dtype}')
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f'unsupported image shape {img.shape}')


@dataclass(frozen=True)
class FileSourceConfig:
    """
    A recorded source read through OpenCV.

    Attributes
    ----------
    path : str
        A video file, or a folder of images (read in name order).
    loop : bool
        Start again at the end.

    """

    path: str
    loop: bool = False

    def __post_init__(self) -> None:
        if not self.path:
            raise ValueError('path must not be empty')
        if not os.path.exists(self.path):
            raise ValueError(f'path {self.path!r} does not exist')


class FileSource:
    """Frames from a video file or a folder of images, as mono8 arrays."""

    def __init__(self, config: FileSourceConfig) -> None:
        self.config = config
        self._files: list[str] = []
        self._index = 0
        self._cap: Optional[cv2.VideoCapture] = None
        if os.path.isdir(config.path):
            self._files = sorted(
                f for f in glob.glob(os.path.join(config.path, '*'))
                if f.lower().endswith(IMAGE_EXTENSIONS))
            if not self._files:
                raise ValueError(f'path {config.path!r}: folder holds no image '
                                 f'({", ".join(IMAGE_EXTENSIONS)})')
        else:
            self._cap = cv2.VideoCapture(config.path)
            if not self._cap.isOpened():
                raise ValueError(f'path {config.path!r}: OpenCV cannot open it as a video')

    def read(self) -> Optional[np.ndarray]:
        """
        Return the next frame, mono8 (H, W), or None at the end.

        Raises
        ------
        ValueError
            If a file of the folder cannot be decoded (the source moves past it).

        """
        if self._cap is not None:
            ok, img = self._cap.read()
            if not ok and self.config.loop:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, img = self._cap.read()
            return to_mono8(img) if ok else None
        if self._index >= len(self._files):
            if not self.config.loop:
                return None
            self._index = 0
        name = self._files[self._index]
        self._index += 1
        img = cv2.imread(name, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f'cannot decode image file {name!r}')
        return to_mono8(img)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
