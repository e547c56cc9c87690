"""
Who published: a ROS endpoint's process, read from its Fast DDS GID (issue 25).

Fast DDS in these wheels has no DDS Security (no SROS2), so a publisher cannot prove who it is.
What the graph does show is each endpoint's GID (``get_publishers_info_by_topic``).  In Fast
DDS 2.14 (rmw_fastrtps_cpp of ros-jazzy-rclpy 7.1.6) a GID is the participant's GUID prefix
(12 bytes) and the entity id (4 bytes); the prefix is ``01 0f`` (eProsima's vendor id), two
bytes of host id, then the **process id, low 16 bits, little-endian** (bytes 4-5).  Measured
here (``python -m needle_common.identity``, which prints it for this process and a child):
bytes 4-5 of every endpoint's GID equal ``pid & 0xffff`` of the process that created it, for
the parent and for child processes.  Every use of that layout goes through ``gid_pid`` and
``gid_host``: if a later Fast DDS changes it, this module is the one place to change, and
``layout_holds`` (checked by the guards at start) says so.

The pid is not a proof: a process can only be told apart from another by what the middleware
puts in its GID, which a malicious process could forge with its own DDS stack.  It defends
against processes that are not the ones the launcher started (a second tracker, a replayed
bag, a test tool, an impostor with the same node name), not against a forger (docs/faults.md,
"Trust model").
"""

import os
from pathlib import Path
from typing import Any, Iterable, Optional

FASTDDS_VENDOR = b'\x01\x0f'
PID_MAX_PATH = Path('/proc/sys/kernel/pid_max')


def gid_pid(gid: bytes) -> Optional[int]:
    """The low 16 bits of the pid of the process that owns the endpoint ``gid`` (None: unknown)."""
    gid = bytes(gid)
    if len(gid) < 12 or gid[:2] != FASTDDS_VENDOR:
        return None
    return int.from_bytes(gid[4:6], 'little')


def gid_host(gid: bytes) -> Optional[bytes]:
    """The host id bytes of a Fast DDS GID (None: not a Fast DDS GID)."""
    gid = bytes(gid)
    if len(gid) < 12 or gid[:2] != FASTDDS_VENDOR:
        return None
    return gid[2:4]


def gid_participant(gid: bytes) -> bytes:
    """The participant part (GUID prefix, 12 bytes) of an endpoint GID."""
    return bytes(gid)[:12]


def pid_matches(gid: bytes, pid: int) -> bool:
    """The endpoint ``gid`` belongs to process ``pid`` (as far as its GID tells: 16 bits)."""
    got = gid_pid(gid)
    return got is not None and got == (int(pid) & 0xFFFF)


def candidate_pids(pid16: int) -> list[int]:
    """The live pids of this host whose low 16 bits are ``pid16``."""
    try:
        pid_max = int(PID_MAX_PATH.read_text())
    except (OSError, ValueError):
        pid_max = 1 << 22
    return [p for p in range(pid16, pid_max, 1 << 16) if p > 0 and os.path.exists(f'/proc/{p}')]


def parent_pid(pid: int) -> Optional[int]:
    """The parent pid of a live process of this host (None: gone or unreadable)."""
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return None
    # 'pid (comm) state ppid ...': comm may hold spaces and parentheses
    return int(stat[stat.rindex(')') + 2:].split()[1])


def child_of(gid: bytes, parent: int) -> bool:
    """The endpoint's process (16-bit pid from its GID) is a live child of ``parent`` here."""
    pid16 = gid_pid(gid)
    if pid16 is None:
        return False
    return any(parent_pid(p) == parent for p in candidate_pids(pid16))


def describe(name: str, gid: bytes) -> str:
    """One publisher in words: node name, GID (hex) and pid, e.g. for an audit line."""
    pid = gid_pid(gid)
    return (f'{name} (gid {bytes(gid).hex() or "unknown"}, '
            f'pid {pid if pid is not None else "unknown"})')


def service_callers(node: Any, service: str) -> str:
    """
    Who may have sent a request to ``node``'s ``service`` (issue 25), each named, in words.

    rclpy hands a service callback no requester identity (its ``rmw_request_id_t`` carries only
    the sequence number), so the candidates are the service's clients in the graph: the
    writers of its request topic (``rq/<node>/<service>Request`` in rmw_fastrtps), each with
    node name, GID and pid.
    """
    ns = node.get_namespace().rstrip('/')
    topic = f'rq{ns}/{node.get_name()}/{service}Request'
    try:
        infos = node.get_publishers_info_by_topic(topic, no_mangle=True)
    except Exception:  # noqa: BLE001 - a graph query on a closing node
        infos = []
    named = [describe(f'{i.node_namespace.rstrip("/")}/{i.node_name}', bytes(i.endpoint_gid))
             for i in infos]
    if not named:
        return 'no client of the service in the graph (a call from inside the process?)'
    if len(named) == 1:
        return named[0]
    return 'an unattributed client (candidates: ' + '; '.join(named) + ')'


def own_host(node: Any) -> Optional[bytes]:
    """The host id of the node's own participant (from its /rosout publisher), or None."""
    for info in node.get_publishers_info_by_topic('/rosout'):
        if info.node_name == node.get_name():
            return gid_host(bytes(info.endpoint_gid))
    return None


def layout_holds(node: Any) -> bool:
    """The node's own endpoints carry its pid where ``gid_pid`` reads it."""
    gids: Iterable[bytes] = (bytes(i.endpoint_gid)
                             for i in node.get_publishers_info_by_topic('/rosout')
                             if i.node_name == node.get_name()
                             and i.node_namespace == node.get_namespace())
    return any(pid_matches(g, os.getpid()) for g in gids)


def _main() -> None:
    """Print the check of the GID layout: this process's endpoints and a child's."""
    import signal
    import subprocess
    import sys
    import time

    import rclpy
    from std_msgs.msg import Bool

    from needle_common.leave import leave

    if len(sys.argv) > 1 and sys.argv[1] == '--child':
        rclpy.init()
        node = rclpy.create_node('identity_child')
        node.create_publisher(Bool, 'identity_check', 10)
        t_end = time.monotonic() + 30.0
        while time.monotonic() < t_end and rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
        return
    rclpy.init()
    node = rclpy.create_node('identity_parent')
    node.create_publisher(Bool, 'identity_check', 10)
    child = subprocess.Popen([sys.executable, '-m', 'needle_common.identity', '--child'],
                             stderr=subprocess.DEVNULL)
    try:
        t_end = time.monotonic() + 30.0
        def names() -> set[str]:
            return {i.node_name for i in node.get_publishers_info_by_topic('/identity_check')}
        while 'identity_child' not in names() and time.monotonic() < t_end:
            rclpy.spin_once(node, timeout_sec=0.1)
        pids = {'identity_parent': os.getpid(), 'identity_child': child.pid}
        ok = True
        for info in node.get_publishers_info_by_topic('/identity_check'):
            gid = bytes(info.endpoint_gid)
            want = pids.get(info.node_name)
            good = want is not None and pid_matches(gid, want)
            ok = ok and good
            print(f'{info.node_name}: gid {gid.hex()} -> pid16 {gid_pid(gid)}; process pid '
                  f'{want} (low 16 bits {None if want is None else want & 0xFFFF}): '
                  f'{"match" if good else "MISMATCH"}')
        print('layout holds' if ok else 'layout does NOT hold')
    finally:
        child.send_signal(signal.SIGINT)
        child.wait()
        leave(node)


if __name__ == '__main__':
    _main()
