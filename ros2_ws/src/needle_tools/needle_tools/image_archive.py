"""
Archive bags: frames stored as ``sensor_msgs/CompressedImage`` (PNG lossless or JPEG).

``needle_bag record --image-format png|jpeg[:Q] [--image-every N]`` writes each image topic
``T`` of the bag as ``T/compressed`` (the image_transport name; ``format`` ``mono8; png
compressed mono8``, as compressed_image_transport writes it, which Foxglove shows as it is)
and, with ``--image-every N``, only every N-th frame; every other message is kept as it came.
The bag's ``metadata.yaml`` names it (``custom_data.needle_archive``: JSON ``{stored topic:
{"topic": T, "format": "png"|"jpeg", "quality": Q, "every": N}}``), and ``BagReader`` hands
the frames back decoded, as ``sensor_msgs/Image`` on ``T``, to replay, report, latency and
the tracking CLI alike (``decode=False`` keeps what is stored).  A stored topic read without
that metadata (a truncated bag) is recognised by its name and type.

The codec works on the serialized bytes (CDR, little endian) with OpenCV, as the recorder and
the reader see them: no rclpy message is built per frame.  mono8, rgb8 and bgr8 frames are
archived; another encoding is stored as it came (``compress_image_cdr`` returns None).
"""

from __future__ import annotations

import json
import struct
from typing import Any, Optional

import numpy as np

from needle_common.conversions import _cdr_read_string, _cdr_string, _cdr_u32, image_view_from_cdr

SUFFIX = '/compressed'
COMPRESSED_TYPE = 'sensor_msgs/msg/CompressedImage'
IMAGE_TYPE = 'sensor_msgs/msg/Image'
METADATA_KEY = 'needle_archive'
JPEG_QUALITY = 90
_CDR_LE = b'\x00\x01\x00\x00'
_CHANNELS = {'mono8': 1, 'rgb8': 3, 'bgr8': 3}


def parse_image_format(text: str) -> tuple[str, int]:
    """``png`` -> (``png``, 0); ``jpeg`` / ``jpeg:75`` -> (``jpeg``, quality); else ValueError."""
    name, _, q = text.strip().lower().partition(':')
    if name == 'jpg':
        name = 'jpeg'
    if name == 'png' and not q:
        return 'png', 0
    if name == 'jpeg':
        try:
            quality = int(q) if q else JPEG_QUALITY
        except ValueError:
            quality = -1
        if 1 <= quality <= 100:
            return 'jpeg', quality
        raise ValueError(f'image format {text!r}: the JPEG quality must be 1..100')
    raise ValueError(f'image format {text!r}: choose png (lossless) or jpeg[:QUALITY]')


def stored_topic(topic: str) -> str:
    """Where an archive bag stores the frames of ``topic``: ``/us/image/compressed``."""
    return topic.rstrip('/') + SUFFIX


def compress_image_cdr(data: bytes, fmt: str, quality: int = JPEG_QUALITY) -> Optional[bytes]:
    """
    A serialized ``sensor_msgs/Image`` as a serialized ``CompressedImage`` (same header).

    None when the encoding is not one archived (mono8, rgb8, bgr8) or the bytes do not parse.
    """
    import cv2

    try:
        v = image_view_from_cdr(data)
    except ValueError:
        return None
    channels = _CHANNELS.get(v.encoding)
    if channels is None or v.is_bigendian or v.step < v.width * channels:
        return None
    rows = np.frombuffer(v.data, dtype=np.uint8).reshape(v.height, v.step)
    img = rows[:, :v.width * channels]
    if channels == 3:
        img = img.reshape(v.height, v.width, 3)
        if v.encoding == 'rgb8':
            img = img[:, :, ::-1]  # OpenCV writes BGR
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == 'jpeg' else [
        cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buf = cv2.imencode('.jpg' if fmt == 'jpeg' else '.png', np.ascontiguousarray(img),
                           params)
    if not ok:
        return None
    head = struct.pack('<iI', v.sec, v.nanosec)
    head += _cdr_string(v.frame_id, len(head))
    head += _cdr_string(f'{v.encoding}; {fmt} compressed {v.encoding}', len(head))
    head += b'\x00' * (-len(head) % 4) + struct.pack('<I', len(buf))
    return b''.join((_CDR_LE, head, buf.tobytes()))


def decompress_image_cdr(data: bytes) -> bytes:
    """A serialized ``CompressedImage`` of :func:`compress_image_cdr` back as an ``Image``."""
    import cv2

    buf = memoryview(data)
    if len(buf) < 12 or bytes(buf[:4]) != _CDR_LE:
        raise ValueError('CompressedImage: not little-endian CDR or too short')
    sec, nanosec = struct.unpack_from('<iI', buf, 4)
    frame_id, off = _cdr_read_string(buf, 12, 'CompressedImage')
    fmt, off = _cdr_read_string(buf, off, 'CompressedImage')
    off += -(off - 4) % 4
    size = _cdr_u32(buf, off, 'CompressedImage')
    payload = np.frombuffer(buf, dtype=np.uint8, count=size, offset=off + 4)
    img = cv2.imdecode(payload, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f'CompressedImage: {fmt!r} data does not decode')
    encoding = fmt.split(';', 1)[0].strip() if ';' in fmt else (
        'mono8' if img.ndim == 2 else 'bgr8')
    if img.ndim == 3 and encoding == 'rgb8':
        img = img[:, :, ::-1]
    elif img.ndim == 3 and encoding == 'mono8':
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    img = np.ascontiguousarray(img)
    h, w = img.shape[:2]
    channels = 1 if img.ndim == 2 else img.shape[2]
    head = struct.pack('<iI', sec, nanosec)
    head += _cdr_string(frame_id, len(head))
    head += b'\x00' * (-len(head) % 4) + struct.pack('<II', h, w)
    head += _cdr_string(encoding, len(head))
    head += b'\x00'
    head += b'\x00' * (-len(head) % 4) + struct.pack('<II', w * channels, img.size)
    return b''.join((_CDR_LE, head, memoryview(img).cast('B')))


def archive_metadata(entries: dict[str, dict[str, Any]]) -> str:
    """The ``custom_data`` text naming an archive's stored topics (JSON, sorted)."""
    return json.dumps(entries, sort_keys=True)


def archived_topics(custom_data: Any, topics: dict[str, str]) -> dict[str, dict[str, Any]]:
    """
    ``{stored topic: {"topic": T, ...}}`` of a bag (its metadata, else recognised by name).

    ``topics`` maps each topic of the bag to its type; a ``.../compressed`` CompressedImage
    topic not named in ``custom_data`` (a bag without metadata.yaml) counts as archived too,
    unless the bag also holds its ``T``.
    """
    out: dict[str, dict[str, Any]] = {}
    text = (custom_data or {}).get(METADATA_KEY) if isinstance(custom_data, dict) else None
    if text:
        try:
            out = {k: dict(v) for k, v in json.loads(text).items() if k in topics}
        except (ValueError, TypeError, AttributeError):
            out = {}
    for topic, msgtype in topics.items():
        if (topic not in out and msgtype == COMPRESSED_TYPE and topic.endswith(SUFFIX)
                and topic[:-len(SUFFIX)] not in topics):
            out[topic] = {'topic': topic[:-len(SUFFIX)], 'format': 'unknown', 'every': 1}
    return out


def archive_bag(src: Any, dst: Any, image_format: str = '', image_every: int = 1,
                compression: str = 'zstd') -> dict[str, Any]:
    """
    Rewrite the bag ``src`` as the archive bag ``dst``: what ``record --image-format`` writes.

    Every message is copied but the frames of each ``sensor_msgs/Image`` topic, which are
    stored as :func:`compress_image_cdr` packs them (``image_format``) and/or thinned to
    every ``image_every``-th.  Returns counts: ``{'frames_in', 'frames_out', 'compress_s',
    'topics': {stored: entry}}``.
    """
    import time

    from needle_tools.bag import BagReader, BagWriter, type_definition

    fmt, quality = parse_image_format(image_format) if image_format else ('', 0)
    if image_every < 1:
        raise ValueError(f'image_every must be >= 1, got {image_every}')
    reader = BagReader(src)  # an archive bag given: its frames decoded, archived again
    writer = BagWriter(dst, compression=compression)
    writer.open()
    conns: dict[str, Any] = {}
    entries: dict[str, dict[str, Any]] = {}
    seen: dict[str, int] = {}
    for topic, ti in reader.info.topics.items():
        image = ti.msgtype == IMAGE_TYPE and (fmt or image_every > 1)
        stored, msgtype = (stored_topic(topic), COMPRESSED_TYPE) if image and fmt else (
            topic, ti.msgtype)
        known = type_definition(msgtype)
        if known is None:
            raise ValueError(f'{topic}: type {msgtype} has no definition in the Jazzy typestore')
        conns[topic] = writer.add_connection(stored, msgtype, msgdef=known[0], rihs01=known[1])
        if image:
            seen[topic] = 0
            entries[stored] = {'topic': topic, 'format': fmt or 'raw',
                               **({'quality': quality} if fmt == 'jpeg' else {}),
                               'every': image_every}
    writer.custom_data[METADATA_KEY] = archive_metadata(entries)
    frames_in = frames_out = 0
    spent = 0.0
    for m in reader.messages():
        data = m.data
        if m.topic in seen:
            k = seen[m.topic]
            seen[m.topic] = k + 1
            frames_in += 1
            if k % image_every:
                continue
            if fmt:
                t = time.thread_time()
                packed = compress_image_cdr(data, fmt, quality)
                spent += time.thread_time() - t
                if packed is None:
                    raise ValueError(f'{m.topic}: a frame of an encoding not archived here')
                data = packed
            frames_out += 1
        writer.write(conns[m.topic], m.log_time_ns, data)
    writer.close()
    return {'frames_in': frames_in, 'frames_out': frames_out, 'compress_s': spent,
            'topics': entries}
