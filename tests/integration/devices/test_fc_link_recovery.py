"""GIVEN an AutopilotLink streaming from a fake ArduPilot, WHEN the link ends the way real links end (issue #19)
-- a TCP peer closes its socket and listens again later (ArduCopter SITL rebooting), a USB serial device
vanishes and comes back under the same udev symlink, a UDP peer goes silent --
THEN, while the peer is away, the link costs under 1 % of a core and writes under 100 log lines a minute,
and within 5 s of the peer coming back it is connected, has requested the rates again, has told its owner
(``on_link_up`` or ``on_fc_reboot``, upon which the daemon asks for the origin again) and delivers data.

Real parts: TCP and UDP sockets on 127.0.0.1, a pseudo-terminal behind a symlink; the fake FC is the one
of ``test_autopilot_link`` (ArduPilot's stream-on-request, COMMAND_ACK, TIMESYNC).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import time
import tty
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as m2

from quadlocd.devices.autopilot import RETRY_MAX_S, AutopilotLink
from quadlocd.devices.reconnect import JITTER, LinkState
from quadlocd.logsetup import setup_logging
from tests.integration.devices.test_autopilot_link import RATES, FakeFc, PtyLink, free_udp_port
from tests.integration.devices.waiting import wait_until

AWAY_TIMEOUT_S = 10.0
"""The longest the peer may have to stay away before the link is in its long-absence state (:func:`_away_long`);
that takes about 3 s."""
RECOVER_S = 5.0
MAX_CPU_FRACTION = 0.01
MAX_LINES_PER_MIN = 100


class TcpPeer:
    """The FC's end of an accepted TCP connection (what FakeFc reads and writes)."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self.sock = sock
        self.fd = sock.fileno()

    def write(self, buf: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.send(bytes(buf))

    def recv(self) -> bytes:
        try:
            return self.sock.recv(4096)
        except OSError:
            return b""

    def close(self) -> None:
        self.sock.close()


class Peer:
    """One kind of FC peer that can go away and come back: :meth:`up` starts a FakeFc (a new boot),
    :meth:`down` ends it the way that kind of link ends."""

    url: str

    async def up(self) -> FakeFc:
        raise NotImplementedError

    def down(self) -> None:
        raise NotImplementedError


class TcpServerPeer(Peer):
    """ArduCopter SITL's TCP port: listens, serves one client, closes everything on reboot, listens again."""

    def __init__(self) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"tcp:127.0.0.1:{self.port}"
        self.listener: socket.socket | None = None
        self.fc: FakeFc | None = None

    async def up(self) -> FakeFc:
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", self.port))
        self.listener.listen(1)
        self.listener.setblocking(False)
        loop = asyncio.get_running_loop()
        conn, _ = await asyncio.wait_for(loop.sock_accept(self.listener), RECOVER_S + 1.0)
        self.fc = FakeFc(TcpPeer(conn))
        self.fc.start()
        return self.fc

    def down(self) -> None:
        assert self.fc is not None and self.listener is not None
        _stop(self.fc)
        self.fc.link.close()
        self.listener.close()


class SerialPeer(Peer):
    """A USB CDC flight controller: a pty behind a udev-like symlink; on reboot the device node vanishes
    (master closed, symlink removed) and comes back as another pty under the same symlink."""

    def __init__(self, tmp: Path) -> None:
        self.link_path = tmp / "ttyFC"
        self.url = str(self.link_path)
        self.master: int | None = None
        self.fc: FakeFc | None = None

    async def up(self) -> FakeFc:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        name = os.ttyname(slave)
        os.close(slave)
        self.link_path.unlink(missing_ok=True)
        self.link_path.symlink_to(name)
        self.master = master
        self.fc = FakeFc(PtyLink(master))
        self.fc.start()
        return self.fc

    def down(self) -> None:
        assert self.fc is not None and self.master is not None
        _stop(self.fc)
        os.close(self.master)
        self.link_path.unlink()


class UdpPeer(Peer):
    """An FC on UDP (mavlink-router, an FC on Ethernet): it just goes silent, and comes back from a new port."""

    def __init__(self) -> None:
        self.port = free_udp_port()
        self.url = f"udpin:127.0.0.1:{self.port}"
        self.fc: FakeFc | None = None

    async def up(self) -> FakeFc:
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.port}", source_system=1, source_component=1)
        self.fc = FakeFc(conn)
        self.fc.start()
        return self.fc

    def down(self) -> None:
        assert self.fc is not None
        _stop(self.fc)
        self.fc.link.close()


def _stop(fc: FakeFc) -> None:
    fc.stop.set()
    fc.join()


def _away_long(link: AutopilotLink, kind: str) -> bool:
    """Whether the link is where any longer absence of the peer leaves it, so the peer may come back now.

    TCP and serial: retrying with the backoff at its ceiling, i.e. waiting ``RETRY_MAX_S`` (+-JITTER) before the next
    attempt (after 0.2, 0.4, 0.8 and 1.6 s: about 3 s after the loss); the uncapped delay before is at most
    1.6 s x (1 + JITTER), below this band. Coming back at the start of that wait is the slowest case of recovery:
    the whole capped delay passes before the link tries again. UDP (nothing to reopen): the heartbeat timeout has
    passed, the link no longer counts the FC alive, and heartbeats resuming count as a reboot."""
    if kind == "udp":
        return not link.fc_alive
    delay = link.health.retry_delay_s
    return link.health.state is LinkState.WAITING and delay is not None and delay >= RETRY_MAX_S * (1.0 - JITTER)


async def _run(peer: Peer, check: Callable[[AutopilotLink, dict[str, Any], FakeFc], Awaitable[None]]) -> None:
    seen: dict[str, Any] = {"imu": 0, "link_up": 0, "reboots": []}

    def on_message(t: float, msg: Any, raw: bytes) -> None:
        if msg.get_type() == "RAW_IMU":
            seen["imu"] += 1

    link = AutopilotLink(peer.url, 115200, 1, 197, on_message, rates_hz=RATES,
                         on_fc_reboot=seen["reboots"].append,
                         on_link_up=lambda: seen.__setitem__("link_up", seen["link_up"] + 1))
    starting = asyncio.ensure_future(peer.up()) if isinstance(peer, TcpServerPeer) else None
    if isinstance(peer, SerialPeer | UdpPeer):
        fc = await peer.up()
    task = asyncio.create_task(link.run())
    try:
        if starting is not None:
            fc = await starting
        await wait_until(lambda: seen["imu"] >= 20, timeout=10.0, what="the stream before")
        await check(link, seen, fc)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        with contextlib.suppress(Exception):
            peer.down()


@pytest.mark.parametrize("kind", ["tcp", "serial", "udp"])
def test_the_link_comes_back_when_the_peer_does_and_is_quiet_meanwhile(kind: str, tmp_path: Path,
                                                                       capfd: pytest.CaptureFixture[str]) -> None:
    setup_logging("info", "json")  # the daemon's default level, on the captured stderr
    peer: Peer = {"tcp": TcpServerPeer, "udp": UdpPeer}.get(kind, lambda: SerialPeer(tmp_path))()  # type: ignore[operator]
    figures: dict[str, float] = {}

    async def check(link: AutopilotLink, seen: dict[str, Any], fc: FakeFc) -> None:
        assert link.health.state is LinkState.CONNECTED
        up_before, reboots_before = seen["link_up"], len(seen["reboots"])
        capfd.readouterr()
        peer.down()
        cpu0, wall0 = time.process_time(), time.monotonic()
        # (polled every 0.25 s: the test's own wake-ups are part of the CPU figure)
        await wait_until(lambda: _away_long(link, kind), timeout=AWAY_TIMEOUT_S, interval=0.25,
                         what="the backoff at its ceiling" if kind != "udp" else "the FC heartbeat timeout")
        figures["down_s"] = time.monotonic() - wall0
        figures["cpu"] = (time.process_time() - cpu0) / figures["down_s"]
        out, err = capfd.readouterr()
        figures["lines_per_min"] = len((out + err).splitlines()) * 60.0 / figures["down_s"]
        if kind != "udp":
            assert link.health.state is not LinkState.CONNECTED  # it noticed the end (on UDP: fc_alive above)
        imu_before = seen["imu"]
        back = time.monotonic()
        new_fc = await peer.up()
        await wait_until(lambda: seen["imu"] >= imu_before + 20, timeout=RECOVER_S, what="the stream after")
        figures["recovered_s"] = time.monotonic() - back
        assert link.health.state is LinkState.CONNECTED
        # the owner was told (and so asks for the origin again), and the new boot was asked for its rates
        assert seen["link_up"] > up_before or len(seen["reboots"]) > reboots_before
        await wait_until(lambda: {c[1] for c in new_fc.commands} >= set(RATES), timeout=RECOVER_S,
                         what="the rates requested of the new boot")
        await wait_until(lambda: all(r == m2.MAV_RESULT_ACCEPTED for r in link.rate_results.values()),
                         timeout=RECOVER_S, what="the rates acknowledged")

    asyncio.run(_run(peer, check))
    with capfd.disabled():
        print(f"{kind}: {figures}")  # (the figures of docs/daemon.md: pytest -s)
    assert figures["cpu"] < MAX_CPU_FRACTION, figures
    assert figures["lines_per_min"] < MAX_LINES_PER_MIN, figures
    assert figures["recovered_s"] < RECOVER_S, figures
