"""
The discovery daemon of the verbs, like ros2's: one long-lived participant that they ask.

A verb that only reads the graph or calls a service (``node list/info``, ``topic info``,
``service list/type/call``, ``lifecycle ...``, ``param ...``, ``echo.py list``) does not start
a DDS participant of its own: it sends its command line to the daemon over a Unix socket and
prints the answer.  The daemon's participant has been in the graph since it started, so its
graph cache is complete and it answers at once (no discovery to wait for), and the graph's
nodes are not made to discover, match and drop one more participant for every look (the issue:
two verbs during a real-time run starved the tracker and the tracking watchdog halted it).
The verbs that move data (``pub``, ``bw``, ``echo``, ``hz``) keep their own participant.

The daemon starts on first use (``ask``: a detached ``python -m needle_tools.daemon``, in its
own session) and runs until ``needle_ros daemon stop``. One per user and ``ROS_DOMAIN_ID``: the
socket is ``$XDG_RUNTIME_DIR`` (else the temporary directory)
``/needle_ros_daemon.<uid>.<domain>.sock``. Before it listens it waits for the graph to settle
(node and topic names unchanged for ``SETTLE_S``, at most ``SETTLE_MAX_S``), so even the first
answer is complete. Requests are served one at a time on the daemon's main thread; it spins its
node only while a verb waits for a service response (the graph cache is kept by the
middleware's own threads). A thread notes when the graph last changed (names, types, endpoint
counts, every 0.2 s): a list is answered at once while the graph is steady, and waits for
discovery to settle (``--quiet``) only right after a participant came or went. Unasked for
``IDLE_S`` (2 h), it exits. Its node is hidden (``_needle_ros_daemon``: the verbs do not list
names that start with ``_``, as ros2 hides them).

Protocol: one JSON line ``{"tool": "ros"|"echo", "argv": [...]}``; one JSON line back
``{"code": n, "stdout": "...", "stderr": "..."}``.  ``{"op": "stop"}`` and ``{"op":
"status"}`` control it.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
from pathlib import Path
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any, Optional

from needle_common.leave import leave

NODE_NAME = '_needle_ros_daemon'
SETTLE_S = 1.0
SETTLE_MAX_S = 6.0
START_TIMEOUT_S = 30.0
# a daemon nobody asked for this long exits (ros2's: 2 h); NEEDLE_ROS_DAEMON_IDLE_S sets it
IDLE_S = float(os.environ.get('NEEDLE_ROS_DAEMON_IDLE_S', 2 * 3600.0))


def socket_path(domain: Optional[str] = None) -> Path:
    """The daemon's socket for this user and ``ROS_DOMAIN_ID`` (default: the environment's)."""
    domain = os.environ.get('ROS_DOMAIN_ID', '0') if domain is None else domain
    base = os.environ.get('XDG_RUNTIME_DIR') or tempfile.gettempdir()
    return Path(base) / f'needle_ros_daemon.{os.getuid()}.{domain.strip() or "0"}.sock'


def _request(doc: dict[str, Any], timeout: float, path: Optional[Path] = None
             ) -> Optional[dict[str, Any]]:
    """Send one request; the reply, or None when no daemon listens."""
    path = path or socket_path()
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    try:
        s.connect(str(path))
    except (FileNotFoundError, ConnectionRefusedError, socket.timeout, OSError):
        s.close()
        return None
    try:
        s.sendall(json.dumps(doc).encode() + b'\n')
        buf = b''
        while not buf.endswith(b'\n'):
            chunk = s.recv(1 << 16)
            if not chunk:
                break
            buf += chunk
    except (socket.timeout, OSError):
        return None
    finally:
        s.close()
    try:
        return json.loads(buf)
    except ValueError:
        return None


def start(timeout: float = START_TIMEOUT_S) -> bool:
    """Start the daemon unless one answers; True once it answers ``status``."""
    if _request({'op': 'status'}, 2.0) is not None:
        return True
    subprocess.Popen([sys.executable, '-m', 'needle_tools.daemon'],
                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True, env=os.environ)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if _request({'op': 'status'}, 2.0) is not None:
            return True
        time.sleep(0.05)  # the daemon settles its graph before it listens
    return False


def ask(tool: str, argv: list[str], timeout: float = 60.0) -> Optional[dict[str, Any]]:
    """Run a verb's command line in the daemon (started if needed); None if none answers."""
    reply = _request({'tool': tool, 'argv': argv}, timeout)
    if reply is None and start():
        reply = _request({'tool': tool, 'argv': argv}, timeout)
    return reply


def relay(tool: str, argv: list[str]) -> Optional[int]:
    """Run ``argv`` in the daemon and print its output here: its exit code, None if none ran."""
    reply = ask(tool, argv)
    if reply is None:
        return None
    sys.stdout.write(reply['stdout'])
    sys.stderr.write(reply['stderr'])
    return int(reply['code'])


def stop() -> bool:
    """Stop the daemon of this domain; False when none ran."""
    return _request({'op': 'stop'}, 10.0) is not None


def status() -> Optional[dict[str, Any]]:
    return _request({'op': 'status'}, 5.0)


# ----------------------------------------------------------------------------------------------
# The daemon process
# ----------------------------------------------------------------------------------------------


class DaemonSession:
    """What a verb runs on in the daemon: the long-lived node, nothing to discover."""

    def __init__(self, rclpy: Any, node: Any, watch_s: float = 0.2) -> None:
        self.rclpy = rclpy
        self.node = node
        self.stop = threading.Event()
        self.discovered = True
        self.last_change = time.monotonic()
        self._closing = threading.Event()
        self._watch = threading.Thread(target=self._watch_graph, args=(watch_s,),
                                       name='graph_watch', daemon=True)
        self._watch.start()

    def _look(self) -> Any:
        """Names, types and each topic's endpoint counts: what a new participant changes."""
        n = self.node
        topics = sorted((t, tuple(ty)) for t, ty in n.get_topic_names_and_types())
        return (sorted(n.get_node_names_and_namespaces()), topics,
                [(n.count_publishers(t), n.count_subscribers(t)) for t, _ in topics],
                sorted((t, tuple(ty)) for t, ty in n.get_service_names_and_types()))

    def _watch_graph(self, period_s: float) -> None:
        """Note when the graph last changed (names only: cheap, off the main thread)."""
        last = None
        while not self._closing.wait(period_s):
            try:
                now = self._look()
            except Exception:  # noqa: BLE001 - the node is being destroyed
                return
            if now != last:
                last = now
                self.last_change = time.monotonic()

    def wait_quiet(self, quiet_s: float, limit_s: float) -> None:
        """
        Until the graph has not changed for ``quiet_s`` (at most ``limit_s``).

        At once while the graph is steady (a running graph): only right after a participant
        came or went does an answer wait for discovery to settle.
        """
        deadline = time.monotonic() + limit_s
        while (time.monotonic() - self.last_change < quiet_s and time.monotonic() < deadline
               and not self.stop.is_set()):
            time.sleep(0.02)

    def close(self) -> None:
        self._closing.set()
        self._watch.join(2.0)

    def spin_until(self, cond: Any, timeout: float = float('inf')) -> bool:
        deadline = time.monotonic() + timeout
        while not self.stop.is_set() and time.monotonic() < deadline:
            if cond():
                return True
            self.rclpy.spin_once(self.node, timeout_sec=0.02)
        return cond()

    def wait_future(self, future: Any, timeout: float) -> Any:
        if not self.spin_until(future.done, timeout):
            raise TimeoutError('no answer')
        return future.result()

    def wait_topic(self, topic: str, timeout: float, type_name: Optional[str]) -> Optional[str]:
        from needle_tools.echo import _Session

        return _Session.wait_topic(self, topic, timeout, type_name)  # type: ignore[arg-type]


def _run_verb(session: DaemonSession, tool: str, argv: list[str]) -> dict[str, Any]:
    from needle_tools import echo, ros_cli

    out, err = io.StringIO(), io.StringIO()
    code = 1
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            mod = ros_cli if tool == 'ros' else echo
            code = mod.run_in(session, argv)
        except SystemExit as exc:  # argparse
            code = exc.code if isinstance(exc.code, int) else 2
        except Exception as exc:  # noqa: BLE001 - reported to the verb, the daemon goes on
            print(f'{tool}: daemon: {type(exc).__name__}: {exc}', file=sys.stderr)
            code = 1
    return {'code': code, 'stdout': out.getvalue(), 'stderr': err.getvalue()}


def _settle(node: Any) -> None:
    def look() -> Any:
        return (sorted(node.get_node_names_and_namespaces()),
                sorted(n for n, _ in node.get_topic_names_and_types()))

    last, since = look(), time.monotonic()
    deadline = since + SETTLE_MAX_S
    while time.monotonic() - since < SETTLE_S and time.monotonic() < deadline:
        time.sleep(0.05)
        now = look()
        if now != last:
            last, since = now, time.monotonic()


def serve(path: Optional[Path] = None, idle_s: float = IDLE_S) -> int:
    """Run the daemon until a ``stop`` request, SIGTERM or ``idle_s`` without a request."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    path = path or socket_path()
    rclpy.init(args=['needle_ros_daemon'], signal_handler_options=SignalHandlerOptions.NO)
    from needle_tools.rosargs import verb_node

    node = verb_node(NODE_NAME)
    session = DaemonSession(rclpy, node)
    stopping = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    signal.signal(signal.SIGINT, lambda *_: stopping.set())
    _settle(node)
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    tmp = path.with_name(f'{path.name}.{os.getpid()}')
    try:
        tmp.unlink(missing_ok=True)
        server.bind(str(tmp))
        server.listen(8)
        if _request({'op': 'status'}, 1.0, path) is not None:
            return 0  # another daemon won the start
        os.replace(tmp, path)
        server.settimeout(0.5)
        started = time.time()
        served = 0
        last_request = time.monotonic()
        while not stopping.is_set():
            try:
                conn, _ = server.accept()
            except socket.timeout:
                if time.monotonic() - last_request > idle_s:
                    break  # nobody asked for idle_s: as ros2's daemon, it goes away
                continue
            last_request = time.monotonic()
            with conn:
                conn.settimeout(10.0)
                buf = b''
                try:
                    while not buf.endswith(b'\n'):
                        chunk = conn.recv(1 << 16)
                        if not chunk:
                            break
                        buf += chunk
                    req = json.loads(buf)
                except (OSError, ValueError):
                    continue
                op = req.get('op')
                if op == 'stop':
                    reply: dict[str, Any] = {'stopped': True}
                    stopping.set()
                elif op == 'status':
                    reply = {'pid': os.getpid(), 'domain': os.environ.get('ROS_DOMAIN_ID', '0'),
                             'socket': str(path), 'up_s': round(time.time() - started, 1),
                             'served': served}
                else:
                    session.stop.clear()
                    reply = _run_verb(session, str(req.get('tool', 'ros')),
                                      [str(a) for a in req.get('argv', [])])
                    served += 1
                try:
                    conn.settimeout(None)
                    conn.sendall(json.dumps(reply).encode() + b'\n')
                except OSError:
                    pass
    finally:
        server.close()
        with contextlib.suppress(OSError):
            if path.exists() and _owner_is_me(path):
                path.unlink()
        tmp.unlink(missing_ok=True)
        session.close()
        leave(node)
    return 0


def _owner_is_me(path: Path) -> bool:
    """Whether ``path`` is (was) this daemon's socket: no other daemon answers on it."""
    return _request({'op': 'status'}, 0.2, path) is None


if __name__ == '__main__':
    sys.exit(serve())
