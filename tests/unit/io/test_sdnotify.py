"""sd_notify datagrams on a real AF_UNIX socket, as systemd receives them."""

from __future__ import annotations

import os
import socket
from pathlib import Path

from quadlocd.io.sdnotify import Notifier


def test_states_arrive_as_key_value_datagrams(tmp_path: Path) -> None:
    path = str(tmp_path / "notify")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)
    server.settimeout(1.0)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())})
    try:
        assert n.enabled and n.watchdog_s == 5.0
        n.notify(READY=1, STATUS="filter initialised")
        assert server.recv(4096) == b"READY=1\nSTATUS=filter initialised"
        n.notify(WATCHDOG=1)
        assert server.recv(4096) == b"WATCHDOG=1"
    finally:
        n.close()
        server.close()


def test_abstract_socket_names_start_with_a_nul() -> None:
    name = f"quadlocd-test-{os.getpid()}"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind("\0" + name)
    server.settimeout(1.0)
    n = Notifier({"NOTIFY_SOCKET": "@" + name})
    try:
        n.notify(STOPPING=1)
        assert server.recv(4096) == b"STOPPING=1"
        assert n.watchdog_s is None
    finally:
        n.close()
        server.close()


def test_without_systemd_nothing_happens_and_a_watchdog_for_another_pid_is_ignored(tmp_path: Path) -> None:
    n = Notifier({})
    assert not n.enabled
    n.notify(READY=1)  # no socket: a no-op
    other = Notifier({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
    assert other.watchdog_s is None
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "missing")})
    gone.notify(READY=1)
    assert gone.errors == 1
