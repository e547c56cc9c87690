"""
Tables for papers: a bag's topics as CSV files (``needle_bag export BAG --csv DIR``).

One CSV per topic (``/robot/joint_states`` -> ``robot.joint_states.csv``), one row per
message, flat columns: ``time_s`` (the log time: the recorder's receive time, s) then every
field by its dotted path (``header.stamp``, ``point.x``), a sequence item by its index
(``position[0]``, ``poses[3].position.y``; as many columns as the longest sequence of the
topic, empty cells in the shorter rows).  Every ``builtin_interfaces/Time`` and ``Duration``
is one column in seconds (``header.stamp`` = sec + nanosec 1e-9, written exactly with 9
decimals: a float would round an epoch stamp to 0.2 us).  Byte sequences (image pixels,
compressed data) are not spread over columns: ``data.size`` gives their length.  A sequence
longer than ``max_items`` keeps its first ``max_items`` (said on stderr).  Topics of a type
that is not importable here are skipped, with a message.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence

from needle_tools.bag import BagReader, resolve_msg_class

MAX_ITEMS = 512  # sequence items spread over columns, per sequence
_TIME_TYPES = ('builtin_interfaces/Time', 'builtin_interfaces/Duration')
_BYTE_TYPES = ('uint8', 'octet', 'byte', 'char')


def csv_name(topic: str) -> str:
    """The file name of a topic's table: ``/robot/joint_states`` -> ``robot.joint_states.csv``."""
    return topic.strip('/').replace('/', '.') + '.csv'


def seconds_text(ns: int) -> str:
    """Nanoseconds as exact decimal seconds, ``1700000002.000000005`` (no float rounding)."""
    sign = '-' if ns < 0 else ''
    sec, nsec = divmod(abs(int(ns)), 1_000_000_000)
    return f'{sign}{sec}.{nsec:09d}'


def _seconds(t: Any) -> str:
    return seconds_text(int(t.sec) * 1_000_000_000 + int(t.nanosec))


def flatten(msg: Any, prefix: str = '', max_items: int = MAX_ITEMS,
            cut: Optional[Callable[[str, int], None]] = None) -> Iterator[tuple[str, Any]]:
    """
    Yield ``(column, value)`` of every leaf field of ``msg`` (see the module docstring).

    ``cut(path, length)`` is called for a sequence longer than ``max_items``.
    """
    for name, ftype in msg.get_fields_and_field_types().items():
        path = f'{prefix}{name}'
        value = getattr(msg, name)
        if ftype in _TIME_TYPES:
            yield path, _seconds(value)
        elif hasattr(value, 'get_fields_and_field_types'):
            yield from flatten(value, path + '.', max_items, cut)
        elif isinstance(value, str):
            yield path, value
        elif isinstance(value, bytes) or hasattr(value, '__len__'):
            inner = ftype.split('<', 1)[-1].split('[', 1)[0].rstrip('>').split(',')[0].strip()
            if inner in _BYTE_TYPES or isinstance(value, bytes):
                yield path + '.size', len(value)
                continue
            if len(value) > max_items and cut is not None:
                cut(path, len(value))
            for k, item in enumerate(value[:max_items]):
                where = f'{path}[{k}]'
                if inner in _TIME_TYPES:
                    yield where, _seconds(item)
                elif hasattr(item, 'get_fields_and_field_types'):
                    yield from flatten(item, where + '.', max_items, cut)
                else:
                    yield where, _plain(item)
        else:
            yield path, _plain(value)


def _plain(v: Any) -> Any:
    if hasattr(v, 'item') and not isinstance(v, (bool, int, float)):
        v = v.item()  # numpy scalar
    if isinstance(v, float):
        return repr(v)  # shortest exact text
    return v


def export_csv(bag: str | Path, out_dir: str | Path, topics: Optional[Sequence[str]] = None,
               max_items: int = MAX_ITEMS, log: Callable[[str], None] = print
               ) -> dict[str, tuple[Path, int]]:
    """
    Write one CSV per topic of ``bag`` into ``out_dir``; return ``{topic: (file, rows)}``.

    Two passes over the bag: the columns of each topic (the union over its messages, in
    first-seen order), then the rows.
    """
    from rclpy.serialization import deserialize_message

    reader = BagReader(bag)
    if reader.info.note:
        log(reader.info.note)
    wanted = [t if t.startswith('/') else '/' + t for t in topics] if topics else sorted(
        reader.info.topics)
    classes: dict[str, Any] = {}
    for topic in wanted:
        ti = reader.info.topics.get(topic)
        if ti is None:
            log(f'export: topic {topic} is not in the bag')
            continue
        cls = resolve_msg_class(ti.msgtype)
        if cls is None:
            log(f'export: type {ti.msgtype} unknown here: topic {topic} skipped')
            continue
        classes[topic] = cls
    cuts: dict[str, int] = {}

    def cut(path: str, n: int) -> None:
        cuts[path] = max(cuts.get(path, 0), n)

    def rows() -> Iterator[tuple[str, dict[str, Any]]]:
        for m in reader.messages(list(classes)):
            msg = deserialize_message(m.data, classes[m.topic])
            row: dict[str, Any] = {'time_s': seconds_text(m.log_time_ns)}
            row.update(flatten(msg, max_items=max_items, cut=cut))
            yield m.topic, row

    columns: dict[str, dict[str, None]] = {t: {'time_s': None} for t in classes}
    for topic, row in rows():
        columns[topic].update(dict.fromkeys(row))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {t: (out / csv_name(t)).open('w', newline='') for t in classes}
    writers = {t: csv.DictWriter(f, fieldnames=list(columns[t]), restval='')
               for t, f in files.items()}
    counts = dict.fromkeys(classes, 0)
    try:
        for w in writers.values():
            w.writeheader()
        for topic, row in rows():
            writers[topic].writerow(row)
            counts[topic] += 1
    finally:
        for f in files.values():
            f.close()
    for path, n in sorted(cuts.items()):
        log(f'export: {path} has up to {n} items; the first {max_items} are in the table')
    return {t: (out / csv_name(t), counts[t]) for t in classes}
