"""systemd's notification protocol (``sd_notify``), without libsystemd.

When systemd starts a ``Type=notify`` service it passes a datagram socket in ``NOTIFY_SOCKET``
(a path, or an abstract name starting with ``@``) and, with ``WatchdogSec=``, the watchdog
interval in ``WATCHDOG_USEC``. A state is one datagram of ``KEY=value`` lines: ``READY=1``,
``STATUS=...``, ``WATCHDOG=1``, ``STOPPING=1``. Outside systemd there is no socket and every
call is a no-op.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends states to systemd (no-op without ``NOTIFY_SOCKET``); never raises on a send."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        self._address = "\0" + address[1:] if address.startswith("@") else address
        self._sock: socket.socket | None = None
        if self._address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        mine = not pid or pid == str(os.getpid())
        self.watchdog_s: float | None = int(usec) * 1e-6 if usec.isdigit() and int(usec) > 0 and mine else None
        """The watchdog interval systemd expects (s), or None without a watchdog."""
        self.errors = 0

    @property
    def enabled(self) -> bool:
        """Whether a notification socket was given."""
        return self._sock is not None

    def notify(self, **state: str | int) -> None:
        """Send ``KEY=value`` lines, e.g. ``notify(READY=1, STATUS="running")``."""
        if self._sock is None:
            return
        text = "\n".join(f"{key}={value}" for key, value in state.items())
        try:
            self._sock.sendto(text.encode("utf-8", errors="replace"), self._address)
        except OSError:
            self.errors += 1

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
