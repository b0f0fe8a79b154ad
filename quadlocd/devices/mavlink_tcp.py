"""MAVLink over TCP for the flight-controller link: a client (``tcp:HOST:PORT``) and a one-peer server
(``tcpin:HOST:PORT``), both ending with an error when the stream ends.

pymavlink's TCP classes never end. On EOF ``mavtcp`` prints "EOF on TCP socket" and returns no bytes, so
a level-triggered reader is woken again at once, for ever: one core spinning and 4.6 million lines in a
minute when ArduCopter SITL rebooted (issue #19). Each failed write prints again. ``mavtcpin`` swaps
its fd for the accepted socket's, behind the back of a watcher on the listening one.

:class:`TcpMavlink` keeps pymavlink's ``mavfile`` (the codec, signing set-up, ``recv_msg``). Its
``recv`` raises :class:`StreamEndedError` at EOF, and a write raises on a reset. What a full send buffer
could not take waits for the next write. Past :data:`MAX_PENDING_BYTES` (a peer that reads nothing)
the stream is ended too. The link then reconnects with its backoff. Keep-alive probes end a
connection whose peer vanished without a FIN (power lost behind a router) within about 5 s.
"""

from __future__ import annotations

import socket
from typing import Final

from pymavlink import mavutil

MAX_PENDING_BYTES: Final = 64 * 1024
"""Bytes a peer may leave unread in our send path before the connection counts as dead."""
CONNECT_TIMEOUT_S: Final = 2.0
"""Longest wait for a TCP connect, or for a peer to connect to a ``tcpin`` listener, s."""
_KEEPALIVE: Final = ((getattr(socket, "TCP_KEEPIDLE", None), 2), (getattr(socket, "TCP_KEEPINTVL", None), 1),
                     (getattr(socket, "TCP_KEEPCNT", None), 3))


class StreamEndedError(ConnectionError):
    """The TCP peer closed the connection, reset it, or stopped reading."""


def split_address(spec: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port)."""
    host, _, port = spec.rpartition(":")
    return host, int(port)


def _tune(sock: socket.socket) -> None:
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for option, value in _KEEPALIVE:
        if option is not None:
            sock.setsockopt(socket.IPPROTO_TCP, option, value)
    sock.setblocking(False)


class TcpMavlink(mavutil.mavfile):  # type: ignore[misc]
    """A connected TCP socket as a pymavlink connection (module docstring); ``address`` names it in errors."""

    def __init__(self, sock: socket.socket, address: str, source_system: int, source_component: int) -> None:
        _tune(sock)
        self.port = sock
        self._pending = b""
        super().__init__(sock.fileno(), address, source_system=source_system, source_component=source_component,
                         use_native=False)

    def recv(self, n: int | None = None) -> bytes:
        """What the socket holds (up to ``n`` bytes), b"" if nothing yet; StreamEndedError at EOF."""
        try:
            data = self.port.recv(65535 if n is None else max(n, 1))
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as e:
            raise StreamEndedError(str(e)) from e
        if not data:
            raise StreamEndedError("the peer closed the connection")
        return data

    def write(self, buf: bytes) -> None:
        """Send ``buf`` after what an earlier write left; StreamEndedError on a reset or a peer that reads nothing."""
        data = self._pending + bytes(buf) if self._pending else bytes(buf)
        try:
            sent = self.port.send(data)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError as e:
            raise StreamEndedError(str(e)) from e
        self._pending = data[sent:]
        if len(self._pending) > MAX_PENDING_BYTES:
            raise StreamEndedError(f"the peer reads nothing ({len(self._pending)} bytes unsent)")

    def close(self) -> None:
        self.port.close()


def connect(spec: str, source_system: int, source_component: int) -> TcpMavlink:
    """A client connection to ``HOST:PORT`` (blocking, at most :data:`CONNECT_TIMEOUT_S`); OSError if refused."""
    sock = socket.create_connection(split_address(spec), timeout=CONNECT_TIMEOUT_S)
    return TcpMavlink(sock, f"tcp:{spec}", source_system, source_component)


class Listener:
    """A ``tcpin`` listening socket, kept across connections (one peer at a time)."""

    def __init__(self, spec: str) -> None:
        self.spec = spec
        self._sock: socket.socket | None = None

    def accept(self, source_system: int, source_component: int) -> TcpMavlink:
        """Wait up to :data:`CONNECT_TIMEOUT_S` for a peer (blocking); TimeoutError if none came."""
        if self._sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(split_address(self.spec))
                sock.listen(1)
            except OSError:
                sock.close()
                raise
            self._sock = sock
        self._sock.settimeout(CONNECT_TIMEOUT_S)
        peer, _ = self._sock.accept()
        return TcpMavlink(peer, f"tcpin:{self.spec}", source_system, source_component)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
