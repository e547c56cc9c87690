"""
OpenIGTLink over TCP (ROS-free): a reconnecting client and a server for several clients.

pyigtl's own ``OpenIGTLinkClient`` keeps only the newest message per device (a frame arriving
while the previous one is being converted replaces it), does not notice a server that closed
the connection while nothing is sent (it then spins on ``recv`` returning nothing), and does
not check the CRC; its ``OpenIGTLinkServer`` serves one client at a time and installs signal
handlers.  These two classes carry every message in order, reconnect, and say why a
connection ended; the messages themselves are pyigtl's (``needle_igtl.conversions``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import selectors
import socket
import threading
import time
from typing import Callable, Optional

from needle_igtl.conversions import Header, HEADER_SIZE, parse_header, Refused

# A body larger than this is taken as a corrupt header (a 1024 x 1024 float32 frame is 4 MB)
MAX_BODY_BYTES = 64 * 1024 * 1024


class StreamBroken(Exception):
    """The byte stream can no longer be framed (a corrupt header): the connection is dropped."""


@dataclass
class LinkStatus:
    """What the client says about its connection (read by the node's diagnostics)."""

    connected: bool = False
    connections: int = 0  # successful connects so far
    last_error: str = ''
    messages: int = 0


class IgtlClient:
    """
    Connect to an OpenIGTLink server, hand every message to ``on_message``, reconnect.

    A thread connects to ``(host, port)`` (retrying every ``reconnect_s``), reads the stream
    message by message and calls ``on_message(header, body)`` in order, from that thread.  A
    header that cannot be one (or announces more than ``max_body`` bytes) drops the connection
    (the stream cannot be re-framed) and ``on_refused(reason)`` is called; so is a lost
    connection's reason through ``on_link(connected, reason)``.  ``on_message`` may raise
    nothing: the caller catches its own errors.
    """

    def __init__(self, host: str, port: int, on_message: Callable[[Header, bytes], None],
                 on_link: Optional[Callable[[bool, str], None]] = None,
                 on_refused: Optional[Callable[[str], None]] = None,
                 reconnect_s: float = 0.5, max_body: int = MAX_BODY_BYTES,
                 stall_s: float = 5.0) -> None:
        self.host, self.port = host, int(port)
        self._on_message = on_message
        self._on_link = on_link or (lambda c, r: None)
        self._on_refused = on_refused or (lambda r: None)
        self._reconnect_s = float(reconnect_s)
        self._max_body = int(max_body)
        self._stall_s = float(stall_s)
        self.status = LinkStatus()
        self._stop = threading.Event()
        self._sock: Optional[socket.socket] = None
        self._thread = threading.Thread(target=self._run, name='igtl_client', daemon=True)

    def start(self) -> 'IgtlClient':
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def _recv_exact(self, sock: socket.socket, n: int, buf: bytearray) -> bool:
        """Fill ``buf`` (length ``n``); False when stopped; ConnectionError on EOF or stall."""
        view = memoryview(buf)
        got = 0
        last = time.monotonic()
        while got < n:
            if self._stop.is_set():
                return False
            try:
                k = sock.recv_into(view[got:], n - got)
            except socket.timeout:
                if got and time.monotonic() - last > self._stall_s:
                    raise ConnectionError(f'stalled {self._stall_s:g} s inside a message '
                                          f'({got} of {n} bytes)') from None
                continue
            if k == 0:
                raise ConnectionError('the server closed the connection')
            got += k
            last = time.monotonic()
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), timeout=2.0)
            except OSError as exc:
                self.status.last_error = f'cannot connect to {self.host}:{self.port}: {exc}'
                self._stop.wait(self._reconnect_s)
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(0.2)  # the stop flag is seen within 0.2 s
            self._sock = sock
            self.status.connected = True
            self.status.connections += 1
            self._on_link(True, f'connected to {self.host}:{self.port}')
            reason = 'stopped'
            try:
                self._read(sock)
            except StreamBroken as exc:
                reason = str(exc)
                self._on_refused(reason)
            except (OSError, ConnectionError) as exc:
                reason = str(exc) or type(exc).__name__
            finally:
                self._sock = None
                self.status.connected = False
                try:
                    sock.close()
                except OSError:
                    pass
            if not self._stop.is_set():
                self.status.last_error = reason
                self._on_link(False, reason)
                self._stop.wait(self._reconnect_s)

    def _read(self, sock: socket.socket) -> None:
        head = bytearray(HEADER_SIZE)
        while self._recv_exact(sock, HEADER_SIZE, head):
            try:
                header = parse_header(bytes(head))
            except Refused as exc:
                raise StreamBroken(f'{exc}; connection dropped') from None
            if header.body_size > self._max_body:
                raise StreamBroken(f'{header.msg_type} {header.device!r}: body of '
                                   f'{header.body_size} bytes announced (limit '
                                   f'{self._max_body}): corrupt header; connection dropped')
            body = bytearray(header.body_size)
            if not self._recv_exact(sock, header.body_size, body):
                return
            self.status.messages += 1
            self._on_message(header, bytes(body))


class IgtlServer:
    """
    An OpenIGTLink server for any number of clients (3D Slicer, a test): ``send`` to all.

    ``port`` 0 binds an ephemeral port (``.port`` says which).  A thread accepts clients and
    reads (and drops) what they send; a writer thread sends the queued messages to every client
    (``send(data)`` queues; beyond ``queue_len`` messages the oldest is dropped and counted,
    unless ``block``).  A client that errors or stalls ``send_timeout_s`` is disconnected.
    """

    def __init__(self, port: int = 18944, host: str = '', queue_len: int = 256,
                 send_timeout_s: float = 2.0) -> None:
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listen.bind((host, int(port)))
        self._listen.listen(8)
        self._listen.setblocking(False)
        self.host = host or '0.0.0.0'
        self.port = self._listen.getsockname()[1]
        self._send_timeout_s = float(send_timeout_s)
        self._queue: deque[bytes] = deque()
        self._queue_len = int(queue_len)
        self._cond = threading.Condition()
        self._clients: list[socket.socket] = []
        self._lock = threading.Lock()
        self.dropped = 0
        self.sent = 0
        self.accepted = 0
        self.last_error = ''
        self._stop = threading.Event()
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listen, selectors.EVENT_READ)
        self._threads = [threading.Thread(target=self._accept_loop, name='igtl_accept',
                                          daemon=True),
                         threading.Thread(target=self._write_loop, name='igtl_write',
                                          daemon=True)]
        for t in self._threads:
            t.start()

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def wait_for_client(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.clients == 0:
            if self._stop.is_set() or time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def send(self, data: bytes, block: bool = False) -> None:
        with self._cond:
            while block and len(self._queue) >= self._queue_len and not self._stop.is_set():
                self._cond.wait(0.1)
            if len(self._queue) >= self._queue_len:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(data)
            self._cond.notify_all()

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until the queue has been written (True) or ``timeout_s`` passed."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue or self._writing:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    _writing = False

    def _drop(self, sock: socket.socket, why: str) -> None:
        """Forget a client and close its socket (the accept thread only: it owns the selector)."""
        with self._lock:
            if sock in self._clients:
                self._clients.remove(sock)
        self.last_error = why
        try:
            self._sel.unregister(sock)
        except (KeyError, ValueError, OSError):
            pass
        try:
            sock.close()
        except OSError:
            pass

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                events = self._sel.select(timeout=0.1)
            except (OSError, ValueError):
                return
            for key, _ in events:
                sock = key.fileobj
                if sock is self._listen:
                    try:
                        client, _ = self._listen.accept()
                    except OSError:
                        continue
                    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    client.settimeout(self._send_timeout_s)
                    with self._lock:
                        self._clients.append(client)
                    self.accepted += 1
                    self._sel.register(client, selectors.EVENT_READ)
                    continue
                try:
                    data = sock.recv(65536)  # readable: what a client sends is read, dropped
                except (BlockingIOError, socket.timeout):
                    continue
                except OSError as exc:
                    self._drop(sock, f'client error: {exc}')
                    continue
                if not data:
                    self._drop(sock, self.last_error if sock not in self._clients
                               and self.last_error else 'client disconnected')

    def _write_loop(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                while not self._queue and not self._stop.is_set():
                    self._cond.wait(0.1)
                if self._stop.is_set():
                    return
                data = self._queue.popleft()
                self._writing = True
                self._cond.notify_all()
            with self._lock:
                clients = list(self._clients)
            for sock in clients:
                try:
                    sock.sendall(data)
                except OSError as exc:
                    # the accept thread owns the selector: it closes the socket once it reads
                    # the end of the connection this shutdown makes
                    with self._lock:
                        if sock in self._clients:
                            self._clients.remove(sock)
                    self.last_error = f'send failed: {exc}'
                    try:
                        sock.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
            self.sent += 1
            with self._cond:
                self._writing = False
                self._cond.notify_all()

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for t in self._threads:
            t.join(2.0)
        with self._lock:
            clients, self._clients = list(self._clients), []
        for sock in clients:
            try:
                sock.close()
            except OSError:
                pass
        try:
            self._sel.close()
        except OSError:
            pass
        self._listen.close()
