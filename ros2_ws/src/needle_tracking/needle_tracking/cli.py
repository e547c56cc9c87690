"""
Command line: ``python -m needle_tracking track BAG --topic /us/image --roi U V``.

Reads a rosbag2 bag (MCAP or sqlite3) of ``sensor_msgs/Image`` frames through
``needle_tools.bag.BagReader`` (the reader of replay: a truncated or unfinished MCAP bag is read
up to its last complete record, said on stderr), runs the Algorithm 5.1 tracker (ROS-free) and
writes CSV to stdout: ``stamp_ns,u_px,v_px,confidence,status,reason,appearance,offset_u_px,
offset_v_px,contrast``, one row per frame; u/v (the needle's centre) are empty and the
confidence 0 where the track is lost; ``appearance`` is the echo the centre was fitted to
(disc, ring, arc, partial_arc), the offsets the centre minus the Algorithm 5.1 blob centroid,
``contrast`` the echo's contrast in units of the surrounding speckle's spread.  A missing or
unreadable bag, a corrupt message, or a missing topic or one of another type, is reported on
stderr with exit code 2.
"""

import argparse
import csv
import math
from pathlib import Path
import sys
from typing import Iterator, Optional, TextIO

from needle_tracking.frames import decode_image
from needle_tracking.tracker import NeedleTracker, STATUS_LOST, TrackerConfig

IMAGE_TYPE = 'sensor_msgs/msg/Image'
COLUMNS = ('stamp_ns', 'u_px', 'v_px', 'confidence', 'status', 'reason', 'appearance',
           'offset_u_px', 'offset_v_px', 'contrast')
EXIT_USAGE = 2


class CliError(Exception):
    """An input problem reported on stderr with exit code 2."""


def _norm_topic(topic: str) -> str:
    return '/' + topic.lstrip('/')


def iter_bag_images(bag: str, topic: str, err: Optional[TextIO] = None
                    ) -> Iterator[tuple[int, object]]:
    """
    Open a rosbag2 bag and return an iterator of (stamp_ns, Image) of ``topic``.

    The bag is read by ``needle_tools.bag.BagReader``, the reader of replay and the other
    tools: a complete bag through rosbags' AnyReader, a truncated or unfinished MCAP bag (no
    footer, no metadata.yaml, e.g. a SIGKILLed recorder) up to its last complete record, with
    a note on ``err`` saying what was recovered.  The bag and topic are checked before this
    returns; messages come in log-time order.  ``stamp_ns`` is the header stamp
    (acquisition), or the bag's log time when it is zero.

    Raises
    ------
    CliError
        For a missing or unreadable bag, a missing topic or a topic of another type (at
        once), or a corrupt message (while iterating).

    """
    from needle_tools.bag import BagError, BagReader, jazzy_typestore

    path = Path(bag)
    if not path.exists():
        raise CliError(f'bag {bag!r} does not exist')
    want = _norm_topic(topic)
    try:
        reader = BagReader(path)
    except (BagError, Exception) as exc:  # noqa: BLE001 - many error types for broken bags
        raise CliError(f'cannot open bag {bag!r}: {type(exc).__name__}: {exc}') from exc
    if reader.info.note and err is not None:
        print(f'note: {reader.info.note}', file=err)
    topics = {_norm_topic(name): (name, info) for name, info in reader.info.topics.items()}
    if want not in topics:
        have = ', '.join(sorted(f'{n} ({i.msgtype})' for n, i in reader.info.topics.items()))
        raise CliError(f'topic {want} not in bag {bag!r} (topics: {have or "none"})')
    name, info = topics[want]
    if info.msgtype != IMAGE_TYPE:
        raise CliError(f'topic {want} has type {info.msgtype}, expected {IMAGE_TYPE}')
    return _messages(reader, name, jazzy_typestore(), bag)


def _messages(reader: object, topic: str, typestore: object, bag: str
              ) -> Iterator[tuple[int, object]]:
    try:
        for m in reader.messages([topic]):
            msg = typestore.deserialize_cdr(m.data, m.msgtype)
            stamp = msg.header.stamp
            ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
            yield (ns if ns > 0 else int(m.log_time_ns)), msg
    except Exception as exc:
        raise CliError(f'bag {bag!r} is truncated or corrupt: '
                       f'{type(exc).__name__}: {exc}') from exc


def _fmt(x: float) -> str:
    return '' if not math.isfinite(x) else f'{x:.3f}'


def track_bag(bag: str, topic: str, roi: Optional[tuple[float, float]], config: TrackerConfig,
              out: TextIO, err: TextIO) -> int:
    """Track every frame of ``topic`` in ``bag``; CSV rows to ``out``. Returns the row count."""
    frames = iter_bag_images(bag, topic, err)
    tracker = NeedleTracker(config, init_uv=roi)
    writer = csv.writer(out, lineterminator='\n')
    writer.writerow(COLUMNS)
    rows = 0
    bad = 0
    for stamp_ns, msg in frames:
        rows += 1
        try:
            frame = decode_image(msg.width, msg.height, msg.step, msg.encoding, msg.data,
                                 msg.is_bigendian)
            if frame.shape[0] < config.roi_size or frame.shape[1] < config.roi_size:
                raise ValueError(f'image {frame.shape[1]}x{frame.shape[0]} smaller than '
                                 f'roi_size {config.roi_size}')
        except ValueError as exc:
            bad += 1
            if bad <= 5:
                print(f'warning: frame {rows - 1} (stamp {stamp_ns}) rejected: {exc}', file=err)
            writer.writerow((stamp_ns, '', '', '0', 'invalid', str(exc), '', '', '', ''))
            continue
        r = tracker.update(frame)
        conf = 0.0 if r.status == STATUS_LOST or not r.ok else r.confidence
        writer.writerow((stamp_ns, _fmt(r.u), _fmt(r.v), f'{conf:.3f}', r.status, r.reason,
                         r.appearance, _fmt(r.offset_u), _fmt(r.offset_v), _fmt(r.contrast)))
    if bad:
        print(f'warning: {bad} of {rows} frames rejected', file=err)
    return rows


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='python -m needle_tracking',
                                description='Needle-tip tracking in transverse ultrasound '
                                            '(Khadem et al. 2016, Algorithm 5.1).')
    sub = p.add_subparsers(dest='command', required=True)
    t = sub.add_parser('track', help='track the needle in a rosbag2 bag of images; CSV out')
    t.add_argument('bag', help='rosbag2 bag directory or .mcap/.db3 file')
    t.add_argument('--topic', default='/us/image', help='sensor_msgs/Image topic')
    t.add_argument('--roi', nargs=2, type=float, metavar=('U', 'V'),
                   help='needle pixel (column, row) in the first frame; automatic if omitted')
    t.add_argument('--roi-size', type=int, default=75, help='ROI side (px)')
    t.add_argument('--mask-diameter', type=int, default=21,
                   help='SUSAN mask diameter (px), about the needle diameter')
    t.add_argument('--needle-diameter', type=float, default=0.0,
                   help='the needle outer diameter (px) for the appearance fit '
                        '(default: the mask diameter)')
    t.add_argument('--max-jump', type=float, default=12.0,
                   help='largest plausible motion (px per frame)')
    t.add_argument('--output', '-o', help='CSV file (default stdout)')
    return p


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = TrackerConfig(roi_size=args.roi_size, mask_diameter_px=args.mask_diameter,
                               max_jump_px=args.max_jump,
                               needle_diameter_px=args.needle_diameter)
        roi = None
        if args.roi is not None:
            roi = (float(args.roi[0]), float(args.roi[1]))
            if not all(math.isfinite(c) and c >= 0 for c in roi):
                raise ValueError(f'--roi must be two finite non-negative pixels, got {roi}')
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    out = open(args.output, 'w', newline='') if args.output else sys.stdout
    try:
        track_bag(args.bag, args.topic, roi, config, out, sys.stderr)
    except CliError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:
        return 0
    finally:
        if args.output:
            out.close()
        else:
            out.flush()
    return 0
