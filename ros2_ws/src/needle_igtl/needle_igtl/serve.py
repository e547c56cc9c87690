#!/usr/bin/env python3
"""
Serve a recorded bag over OpenIGTLink, as a PLUS Server replaying a recording.

Usage::

    needle_igtl_serve BAG [--port 18944] [--host 127.0.0.1] [--rate 1.0] [--loop]
        [--wait-for-client S] [--image-topic /us/image] [--joint-topic /robot/joint_states]
        [--image-device Image_Reference] [--probe-device ProbeToReference]
        [--pixel-size 6.3e-5] [--origin 320 240] [--pace stamps|log] [--duration S]
        [--restamp]

Every frame of ``--image-topic`` (mono8 or mono16) becomes an IMAGE message of
``--image-device`` (uint8 / uint16, spacing ``--pixel-size`` in mm, placed in the transverse
plane at the probe's depth: columns along y, rows along z, pixel ``--origin`` at y = z = 0), and
every sample of ``--joint-topic`` a TRANSFORM of ``--probe-device`` (ProbeToReference with the
Reference = the tissue frame in mm: identity rotation, translation (1000 probe, 0, 0)).  They go
out in the bag's order at the recorded rate: when their header stamps are due (``--pace
stamps``, the acquisition clock, steady however the recorder received them; ``--pace log``:
the receive times), ``--rate`` scales it, each stamped with
its message's header stamp (exact to the nanosecond; ``--restamp``: the wall clock now, the
recorded intervals kept).  ``--wait-for-client S`` holds the start until a client connected
(0: start at once, as PLUS does).  Any OpenIGTLink client can connect: igtl_source, 3D Slicer.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import signal
import sys
import threading
import time
from typing import Any, Optional

import numpy as np

from needle_common.conversions import image_view_from_cdr
from needle_igtl.conversions import image_message, transform_message
from needle_igtl.transport import IgtlServer
from needle_tools.bag import BagError, BagReader


def frame_of(data: bytes) -> tuple[int, np.ndarray]:
    """(stamp ns, pixels uint8/uint16 (H, W)) of a serialized mono8/mono16 Image."""
    v = image_view_from_cdr(data)
    if v.encoding in ('mono8', '8UC1'):
        dtype: Any = np.uint8
    elif v.encoding in ('mono16', '16UC1'):
        dtype = np.dtype('>u2' if v.is_bigendian else '<u2')
    else:
        raise ValueError(f'encoding {v.encoding!r}: only mono8 and mono16 frames are served')
    item = np.dtype(dtype).itemsize
    if v.step < v.width * item or len(v.data) < v.step * v.height:
        raise ValueError(f'image {v.width}x{v.height} step {v.step}: data of {len(v.data)} '
                         'bytes too short')
    rows = np.frombuffer(v.data, np.uint8, count=v.step * v.height).reshape(v.height, v.step)
    img = rows[:, :v.width * item].copy().view(dtype).reshape(v.height, v.width)
    return v.sec * 1_000_000_000 + v.nanosec, img.astype(img.dtype.newbyteorder('='))


def probe_of(data: bytes) -> Optional[tuple[int, float]]:
    """(stamp ns, probe joint m) of a serialized JointState (None without a probe joint)."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    msg = deserialize_message(data, JointState)
    names = list(msg.name)
    if 'probe' not in names:
        return None
    return (msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec,
            float(msg.position[names.index('probe')]))


def serve(server: IgtlServer, bag: Path, rate: float = 1.0, image_topic: str = '/us/image',
          joint_topic: str = '/robot/joint_states', image_device: str = 'Image_Reference',
          probe_device: str = 'ProbeToReference', pixel_size_m: float = 6.3e-5,
          origin_px: tuple[float, float] = (320.0, 240.0), restamp: bool = False,
          stop: Optional[threading.Event] = None, log: Any = print, pace: str = 'stamps',
          duration_s: float = 0.0) -> dict[str, int]:
    """
    Send the bag's frames and probe positions to ``server``'s clients; counts per kind.

    ``pace`` 'stamps' sends each message when its header stamp is due (the acquisition clock:
    a steady 30 frames/s however the recorder received them), 'log' when its receive time is;
    a message older than the last one sent goes at once.  ``duration_s`` > 0 serves only that
    much (of the pacing clock) from the first message.
    """
    reader = BagReader(bag)
    if reader.info.note:
        log(reader.info.note)
    topics = [t for t in (image_topic, joint_topic) if t in reader.info.topics]
    if image_topic not in topics:
        raise ValueError(f'{bag}: no {image_topic} (topics: {", ".join(reader.info.topics)})')
    counts = {'frames': 0, 'transforms': 0, 'skipped': 0}
    spacing_mm = pixel_size_m * 1000.0
    probe_mm = 0.0
    if pace not in ('stamps', 'log'):
        raise ValueError(f"pace must be 'stamps' or 'log', got {pace!r}")
    t0_wall = t0_bag = None
    shift_ns = 0
    for msg in reader.messages(topics):
        if stop is not None and stop.is_set():
            break
        try:
            if msg.topic == image_topic:
                stamp, img = frame_of(msg.data)
            else:
                got = probe_of(msg.data)
                if got is None:
                    counts['skipped'] += 1
                    continue
                stamp, probe_m = got
        except ValueError as exc:
            counts['skipped'] += 1
            log(f'needle_igtl_serve: {msg.topic} message at {msg.log_time_ns}: {exc}; skipped')
            continue
        clock = stamp if pace == 'stamps' else msg.log_time_ns
        if t0_wall is None:
            t0_wall, t0_bag = time.monotonic(), clock
        if duration_s > 0 and clock - t0_bag > duration_s * 1e9:
            break
        due = t0_wall + (clock - t0_bag) * 1e-9 / rate
        delay = due - time.monotonic()
        if delay > 0 and (stop.wait(delay) if stop is not None else time.sleep(delay)):
            break
        if restamp:
            if not shift_ns and not counts['frames'] and not counts['transforms']:
                shift_ns = time.time_ns() - stamp
            stamp += shift_ns
        if msg.topic == image_topic:
            server.send(image_message(image_device, img, stamp, spacing_mm, origin_px,
                                      probe_mm), block=True)
            counts['frames'] += 1
        else:
            probe_mm = probe_m * 1000.0
            m = np.eye(4)
            m[0, 3] = probe_mm
            server.send(transform_message(probe_device, m, stamp), block=True)
            counts['transforms'] += 1
    server.flush()
    return counts


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog='needle_igtl_serve',
        description="Serve a bag's frames and probe positions over OpenIGTLink (a PLUS "
        'Server replaying a recording).')
    parser.add_argument('bag', help='bag directory or .mcap file')
    parser.add_argument('--port', type=int, default=18944, help='TCP port (0: any free one)')
    parser.add_argument('--host', default='127.0.0.1',
                        help="interface to listen on ('' = all)")
    parser.add_argument('--rate', type=float, default=1.0, help='time scale (2 = twice as fast)')
    parser.add_argument('--loop', action='store_true', help='serve the bag again and again')
    parser.add_argument('--wait-for-client', type=float, default=0.0, metavar='S',
                        help='wait up to S s for a client before starting (0: start at once)')
    parser.add_argument('--image-topic', default='/us/image')
    parser.add_argument('--joint-topic', default='/robot/joint_states')
    parser.add_argument('--image-device', default='Image_Reference')
    parser.add_argument('--probe-device', default='ProbeToReference')
    parser.add_argument('--pixel-size', type=float, default=6.3e-5, metavar='M',
                        help='pixel spacing sent with the frames, m (default 6.3e-5)')
    parser.add_argument('--origin', type=float, nargs=2, default=(320.0, 240.0),
                        metavar=('U', 'V'), help='pixel of y = z = 0 (default 320 240)')
    parser.add_argument('--pace', choices=('stamps', 'log'), default='stamps',
                        help="send at the header stamps' rate (the acquisition, default) or at "
                        'the recorded receive times')
    parser.add_argument('--duration', type=float, default=0.0, metavar='S',
                        help='serve only S seconds from the start (0: all)')
    parser.add_argument('--restamp', action='store_true',
                        help='stamp with the wall clock now (recorded intervals kept)')
    args = parser.parse_args(argv)
    try:
        if not args.rate > 0:
            raise ValueError(f'--rate must be > 0, got {args.rate}')
        if not 1e-7 <= args.pixel_size <= 1e-2:
            raise ValueError(f'--pixel-size must be in [1e-7, 1e-2] m, got {args.pixel_size}')
        BagReader(args.bag)
        server = IgtlServer(port=args.port, host=args.host)
    except (ValueError, BagError, OSError) as exc:
        print(f'needle_igtl_serve: {exc}', file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f'needle_igtl_serve: serving {args.bag} on {server.host}:{server.port}', flush=True)
    try:
        if args.wait_for_client > 0:
            if not server.wait_for_client(args.wait_for_client):
                print(f'needle_igtl_serve: no client within {args.wait_for_client:g} s',
                      file=sys.stderr)
                return 1
            print('needle_igtl_serve: client connected', flush=True)
        while not stop.is_set():
            counts = serve(server, Path(args.bag), args.rate, args.image_topic,
                           args.joint_topic, args.image_device, args.probe_device,
                           args.pixel_size, tuple(args.origin), args.restamp, stop,
                           log=lambda s: print(s, flush=True), pace=args.pace,
                           duration_s=args.duration)
            print(f'needle_igtl_serve: served {counts["frames"]} frames, '
                  f'{counts["transforms"]} transforms ({counts["skipped"]} skipped) to '
                  f'{server.accepted} client(s)', flush=True)
            if not args.loop:
                break
    except ValueError as exc:
        print(f'needle_igtl_serve: {exc}', file=sys.stderr)
        return 2
    finally:
        server.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
