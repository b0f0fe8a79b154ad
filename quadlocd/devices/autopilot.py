"""The flight-controller link: one pymavlink connection, its reader and its reconnection, driving an FC session.

One ``mavutil.mavlink_connection`` per link (protocols.md section 6.2: never two objects on one
endpoint), read without blocking the event loop: ``loop.add_reader`` on ``conn.fd`` (pymavlink
reads are non-blocking; one read, a whole UDP datagram, per readiness), or a reader thread where
there is no fd; never ``recv_match(blocking=True)``. Every received message goes to
``on_message(arrival_time, msg, raw_bytes)``, ``arrival_time`` being :func:`quadlocd.io.clock.now` (s) when it
was read and ``raw_bytes`` the packet as received (for the recorder). Every packet sent goes to
``on_sent(time, raw_bytes)``.

Decoding: on a link without signing, the unsigned MAVLink 2 packets of plain types (no array or
string field: the IMU, barometer, attitude, clock and heartbeat messages) are CRC-checked and
decoded by :mod:`~quadlocd.protocols.mavlink_wire`'s per-type templates into the objects
pymavlink's decoder gives (the same attributes), at a third of its cost, as long as a read starts with such packets;
everything else (MAVLink 1, other types, damage, whatever follows the first such packet in a
read, a packet a serial read cut short, and every packet of a signed link, whose signatures
pymavlink checks) goes to the codec's ``parse_buffer``.

The connection always speaks MAVLink 2 with the ardupilotmega dialect: pymavlink would
otherwise start in MAVLink 1 and, on the first MAVLink 2 packet, replace its codec object,
dropping any signing set up on it.

The session (:class:`~quadlocd.protocols.fc_session.FcSession`, sans I/O, the class replay
uses too) owns the upkeep: our HEARTBEAT (onboard controller, our component) at
``heartbeat_hz`` and TIMESYNC requests at ``timesync_hz`` (and answers to the FC's own
requests); after the first FC heartbeat on a connection, MAV_CMD_SET_MESSAGE_INTERVAL for each
of ``rates_hz``, one at a time, each retried until a COMMAND_ACK comes back (ArduPilot does not
keep these across reboots); FC reboot detection (a reading of the FC boot clock, a message
timestamp or a TIMESYNC ``tc1``, more than 1 s behind the previous one, or FC heartbeats
resuming after a gap of more than 3 s), upon which the rates are requested again, the clock
estimate restarts and ``on_fc_reboot(reason)`` is called; the FC clock estimate
(:class:`~quadlocd.core.timebase.FcClock`), fed with every TIMESYNC round trip and every
FC-timestamped arrival. The link hands the session every FC message (with its arrival time
and ``time.monotonic()``, the clock of its timeouts and round trips) and every message it
sends, acts on what the session answers, and polls it from one timer task.

The FC is the component ``fc_component_id`` (1, the autopilot) of system ``system_id``: we
use the vehicle's system id as our own (protocols.md section 4.6).

Link loss: every kind of link detects its own end and is reopened with the backoff of
:mod:`quadlocd.devices.reconnect` (0.2 s doubling to 5 s; one warning when it is lost, then a
summary a minute while it stays down):

- TCP (``tcp:`` client, ``tcpin:`` server; :mod:`quadlocd.devices.mavlink_tcp`): EOF, a reset,
  or a peer that reads nothing end the connection (pymavlink's own TCP classes never did);
- serial: a read or write error (EIO/ENODEV: the device vanished), or no FC heartbeat for 3 s,
  end it; the path is reopened when it exists again (a udev symlink coming back);
- UDP: the bound socket stays; after 3 s without an FC heartbeat :attr:`AutopilotLink.fc_alive`
  turns False, and heartbeats resuming count as a reboot.

The first FC heartbeat on each connection requests the rates and calls ``on_link_up()``; a
detected reboot calls ``on_fc_reboot(reason)`` (the owner sends the origin again in both cases).

Signing (protocols.md section 4.7): with a 32-byte key everything we send is signed and
every incoming message that is not correctly signed is refused (counted, never passed on),
except RADIO_STATUS, which radios inject unsigned (as ArduPilot allows).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final

import structlog
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.errors import DeviceGoneError
from quadlocd.core.timebase import ClockQuality, FcClock
from quadlocd.devices import mavlink_tcp
from quadlocd.devices.reconnect import Backoff, Health, Reconnect
from quadlocd.io import clock
from quadlocd.protocols.fc_session import (
    HEARTBEAT_TIMEOUT_S,
    FcHeard,
    FcRebooted,
    FcSession,
    LinkUp,
    RateRefused,
    Send,
)
from quadlocd.protocols.mavlink import MAVLink, MavMessage, new_mav
from quadlocd.protocols.mavlink_wire import (
    CRC_LEN,
    MAGIC_V2,
    V2_OVERHEAD,
    crc_ok,
    decode_plain,
    packet_msg_id,
    plain_type,
)

DEFAULT_RATES_HZ: Final[Mapping[int, float]] = {
    mavlink2.MAVLINK_MSG_ID_RAW_IMU: 100.0,
    mavlink2.MAVLINK_MSG_ID_SCALED_PRESSURE: 50.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
}
"""Message id -> requested rate, Hz."""

SIGNING_KEY_LEN: Final = 32
"""MAVLink 2 signing key length, bytes."""
RETRY_MAX_S: Final = 2.0
"""Longest wait between attempts to reopen the FC link, s: a peer that is back (SITL listening again, the USB
device re-enumerated) is found within this (the devices' default ceiling is 5 s)."""
UDP_RCVBUF_BYTES: Final = 2 * 1024 * 1024
"""Receive buffer asked for on a UDP link, bytes: the default (~208 KiB, about 200 small datagrams on Linux,
which charges each one ~1 KiB) overflows after about a second of the FC's stream while the event loop is
busy; this holds ten times as long. Linux caps it at ``net.core.rmem_max`` (docs/daemon.md)."""

_READ_SIZE = 65535  # bytes per read: any UDP datagram, or all a serial port holds
_READER_POLL_S = 0.002
_WATCHDOG_S = 0.5
_NETWORK_SCHEMES = ("udpin:", "udpout:", "udpbcast:", "udp:", "tcpin:", "tcp:", "mcast:")
_log = structlog.get_logger(__name__)


def parse_unsigned(mav: MAVLink, data: bytes) -> list[tuple[MavMessage, bytes | None]]:
    """The messages in ``data`` (one read of a link without signing), each with its packet (None: use its msgbuf).

    Whole unsigned MAVLink 2 packets of plain types at the start, with a good CRC, are decoded by template
    (module docstring) unless ``mav`` holds the start of a packet from an earlier read; from the first
    other byte on, ``data`` goes to ``mav.parse_buffer`` (which then keeps what a serial read cut short).
    """
    out: list[tuple[MavMessage, bytes | None]] = []
    pos = 0
    n = len(data)
    if not mav.buf_len():
        while pos + V2_OVERHEAD <= n and data[pos] == MAGIC_V2 and not data[pos + 2]:
            end = pos + V2_OVERHEAD + data[pos + 1]
            wt = plain_type(packet_msg_id(data, pos)) if end <= n else None
            if wt is None or not crc_ok(data, pos, end - CRC_LEN, wt.crc_extra):
                break
            packet = data[pos:end]
            out.append((decode_plain(packet, wt), packet))
            pos = end
    if pos < n:
        out.extend((msg, None) for msg in mav.parse_buffer(data[pos:] if pos else data) or ())
    return out


def grow_receive_buffer(sock: socket.socket, size: int) -> int:
    """Ask for a ``size``-byte receive buffer on ``sock``; the bytes the kernel gives (Linux reports twice what
    it was asked, the bookkeeping included, and caps the request at ``net.core.rmem_max``). Warns once when
    the cap leaves less than asked."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    if got < size:
        _log.warning("udp receive buffer smaller than asked", asked_bytes=size, got_bytes=got,
                     fix=f"sysctl -w net.core.rmem_max={size} (docs/daemon.md)")
    return got


# -- the link ----------------------------------------------------------------------------------


def _allow_unsigned(mav: MAVLink, msg_id: int) -> bool:
    """pymavlink's ``allow_unsigned_callback``: only RADIO_STATUS may come unsigned."""
    return bool(msg_id == mavlink2.MAVLINK_MSG_ID_RADIO_STATUS)


class AutopilotLink:
    """The MAVLink link to the flight controller (see the module docstring).

    ``url``/``baud``: pymavlink connection string (``udpin:HOST:PORT``, ``udpout:``, ``tcp:``,
    a serial device) and serial baud rate. ``system_id``/``component_id``: our ids.
    ``signing_key``: 32 bytes, or None for no signing. ``rates_hz``: message id -> rate (Hz)
    to request. ``use_reader_thread``: read in a thread even where an fd could be watched.
    Callbacks run on the event loop; an exception from one is treated like a lost link
    (logged with its traceback, then reconnect).
    """

    def __init__(
        self,
        url: str,
        baud: int,
        system_id: int,
        component_id: int,
        on_message: Callable[[float, MavMessage, bytes], None],
        signing_key: bytes | None = None,
        *,
        rates_hz: Mapping[int, float] = DEFAULT_RATES_HZ,
        on_sent: Callable[[float, bytes], None] | None = None,
        on_fc_reboot: Callable[[str], None] | None = None,
        on_link_up: Callable[[], None] | None = None,
        fc_component_id: int = mavlink2.MAV_COMP_ID_AUTOPILOT1,
        heartbeat_hz: float = 1.0,
        timesync_hz: float = 1.0,
        use_reader_thread: bool = False,
        backoff: Backoff | None = None,
    ) -> None:
        if signing_key is not None and len(signing_key) != SIGNING_KEY_LEN:
            raise ValueError(f"a MAVLink signing key is {SIGNING_KEY_LEN} bytes, got {len(signing_key)}")
        self.url = url
        self.baud = baud
        self.system_id = system_id
        self.component_id = component_id
        self.fc_component_id = fc_component_id
        self.signing_key = signing_key
        self.heartbeat_hz = heartbeat_hz
        self.timesync_hz = timesync_hz
        self.use_reader_thread = use_reader_thread
        self._on_message = on_message
        self._on_sent = on_sent
        self._on_fc_reboot = on_fc_reboot
        self._on_link_up = on_link_up
        self._network = url.startswith(_NETWORK_SCHEMES)
        self._reconnect = Reconnect(f"mavlink {url}", backoff if backoff is not None else Backoff(max_s=RETRY_MAX_S))
        self._counters = self._reconnect.health.counters
        for key in ("messages", "bad_data", "signature_rejects", "sent"):
            self._counters[key] = 0
        self.session = FcSession(system_id, component_id, rates_hz=rates_hz, fc_component_id=fc_component_id,
                                 heartbeat_hz=heartbeat_hz, timesync_hz=timesync_hz, counters=self._counters)
        """The FC session this link drives (clock, reboots, TIMESYNC, rate requests; counted in :attr:`health`)."""
        self._listener = mavlink_tcp.Listener(url.removeprefix("tcpin:")) if url.startswith("tcpin:") else None
        self._lock = threading.Lock()  # the codec, when a reader thread shares it
        self._conn: Any = None
        self._lost: asyncio.Future[None] | None = None
        self._wake: asyncio.Event | None = None  # set when the session has something due before _upkeep_due
        self._upkeep_due = 0.0  # monotonic time the upkeep task sleeps until
        self._connected_at = 0.0  # monotonic

    # -- public ---------------------------------------------------------------------------------

    @property
    def health(self) -> Health:
        """Link state, last data time, reconnects and counters (messages, bad_data, signature_rejects, ...)."""
        return self._reconnect.health

    @property
    def fc_alive(self) -> bool:
        """Whether FC heartbeats are coming (False after :data:`HEARTBEAT_TIMEOUT_S` without one; checked at 2 Hz)."""
        return self.session.fc_alive

    @property
    def rates_hz(self) -> dict[int, float]:
        """Message id -> rate requested (Hz)."""
        return self.session.rates_hz

    @property
    def clock(self) -> FcClock:
        """The FC clock estimate (also via :attr:`offset_s`, :attr:`clock_quality`)."""
        return self.session.clock

    @property
    def rate_results(self) -> dict[int, int | None]:
        """Message id -> MAV_RESULT of the last SET_MESSAGE_INTERVAL (None: not acknowledged yet)."""
        return self.session.rate_results

    @property
    def offset_s(self) -> float | None:
        """FC boot clock -> companion UNIX time offset (s), or None before any evidence."""
        return self.clock.offset_s

    @property
    def clock_quality(self) -> ClockQuality:
        """Round trip, spread and source of :attr:`offset_s`."""
        return self.clock.quality

    def fc_time_to_local(self, t_fc_s: float) -> float:
        """FC boot-clock time (s) -> estimation time base (companion UNIX s).

        Always available inside ``on_message`` for FC messages stamped with the boot clock
        (the clock is fed before the callback); ValueError before any evidence.
        """
        return self.clock.to_local(t_fc_s)

    def send(self, msg: MavMessage) -> bytes:
        """Pack ``msg`` with our ids (signed if a key is set), send it, and return the packet.

        The packet also goes to ``on_sent``, like the link's own HEARTBEAT, TIMESYNC and
        COMMAND_LONG packets: record from there (once), not from the return value as well.
        Synchronous, so safe from any coroutine. Raises :class:`DeviceGoneError` when the link
        is not open or the write failed.
        """
        return self.send_many((msg,))[0]

    def send_many(self, msgs: Sequence[MavMessage]) -> list[bytes]:
        """:meth:`send` for messages that go together, in one write (one UDP datagram); the packets.

        Packed in order, each with the next sequence number; each packet goes to ``on_sent``.
        """
        conn = self._conn
        if conn is None:
            raise DeviceGoneError(f"{self.url}: flight-controller link is not open")
        with self._lock:
            mav = conn.mav
            packets = []
            for msg in msgs:  # what MAVLink.send does, but one write for all
                packet = bytes(msg.pack(mav))
                mav.seq = (mav.seq + 1) % 256
                mav.total_packets_sent += 1
                mav.total_bytes_sent += len(packet)
                packets.append(packet)
            try:
                conn.write(packets[0] if len(packets) == 1 else b"".join(packets))
                failed = None if not conn.portdead else "write failed"  # pymavlink's serial write flags the port
            except OSError as e:  # our TCP connection's end
                failed = str(e)
        if failed is not None:
            error = DeviceGoneError(f"{self.url}: {failed}")
            self._lose(error)
            raise error
        self._counters["sent"] += len(packets)
        t, t_monotonic = clock.now(), time.monotonic()
        for msg in msgs:
            self.session.on_sent(t, msg, t_monotonic)
        if self._on_sent is not None:
            for packet in packets:
                self._on_sent(t, packet)
        return packets

    async def run(self) -> None:
        """Keep the link up until cancelled; raises only CancelledError."""
        try:
            await self._reconnect.supervise(lambda: asyncio.to_thread(self._open), self._serve, None,
                                            # pymavlink's open raises OSError, SerialException, ValueError, ...
                                            (DeviceGoneError, OSError, ValueError), "mavlink", url=self.url)
        finally:
            if self._listener is not None:
                self._listener.close()

    # -- connection -----------------------------------------------------------------------------

    def _connection(self) -> Any:
        """A new connection of the url's kind (blocking): ours for TCP, pymavlink's for serial and UDP."""
        ids = self.system_id, self.component_id
        if self.url.startswith("tcp:"):
            return mavlink_tcp.connect(self.url.removeprefix("tcp:"), *ids)
        if self._listener is not None:
            return self._listener.accept(*ids)
        return mavutil.mavlink_connection(self.url, baud=self.baud, source_system=ids[0], source_component=ids[1])

    def _open(self) -> Any:
        """Open the connection (blocking), MAVLink 2 codec and signing installed."""
        conn = self._connection()
        mav = new_mav(self.system_id, self.component_id)
        mav.file = conn
        conn.mav = mav
        conn.WIRE_PROTOCOL_VERSION = mavlink2.WIRE_PROTOCOL_VERSION
        conn.first_byte = False  # never auto-switch versions (which would replace mav)
        if self.signing_key is not None:
            conn.setup_signing(self.signing_key, sign_outgoing=True, allow_unsigned_callback=_allow_unsigned)
        sock = getattr(conn, "port", None)
        if isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM:
            self._counters["rcvbuf_bytes"] = grow_receive_buffer(sock, UDP_RCVBUF_BYTES)
        return conn

    async def _serve(self, conn: Any) -> None:
        """Run the link on ``conn`` until it is lost (raises DeviceGoneError), then close it."""
        loop = asyncio.get_running_loop()
        self._conn = conn
        lost: asyncio.Future[None] = loop.create_future()
        self._lost = lost
        self._connected_at = time.monotonic()
        self.session.connected(self._connected_at)
        self._wake = asyncio.Event()
        stop_thread = threading.Event()
        thread: threading.Thread | None = None
        watched_fd: int | None = None
        if conn.fd is not None and not self.use_reader_thread:
            watched_fd = conn.fd
            loop.add_reader(watched_fd, self._on_readable)
        else:
            thread = threading.Thread(target=self._reader_thread, args=(conn, loop, stop_thread),
                                      name=f"mavlink {self.url}", daemon=True)
            thread.start()
        tasks = [loop.create_task(coro) for coro in (self._upkeep(), self._watchdog())]
        for task in tasks:
            task.add_done_callback(self._task_done)
        try:
            await lost
        finally:
            self._conn = None
            self._lost = None
            self._wake = None
            if watched_fd is not None:
                loop.remove_reader(watched_fd)
            stop_thread.set()
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            if thread is not None:
                await asyncio.to_thread(thread.join)
            with contextlib.suppress(Exception):
                conn.close()

    def _lose(self, error: BaseException) -> None:
        """End the current connection with ``error`` (the first error wins)."""
        lost = self._lost
        if lost is not None and not lost.done():
            lost.set_exception(error)

    def _task_done(self, task: asyncio.Task[None]) -> None:
        if not task.cancelled() and (error := task.exception()) is not None:
            self._lose(error)

    # -- receiving ------------------------------------------------------------------------------

    def _on_readable(self) -> None:
        """add_reader callback: read once (a UDP datagram, what a serial port holds) and parse it, stamped with
        the wake-up time (module docstring: decoding). pymavlink's ``recv_msg`` would read and parse once per
        message, and do bookkeeping we do not use."""
        conn = self._conn
        if conn is None:
            return
        t, t_monotonic = clock.now(), time.monotonic()
        try:
            # One read per readiness (the fd is watched level-triggered: what is left wakes the loop again, after
            # the others had their turn), so no read is spent finding the socket empty.
            data = conn.recv(_READ_SIZE)
            if not data:
                return
            mav = conn.mav
            if self.signing_key is None:
                for msg, packet in parse_unsigned(mav, data):
                    self._dispatch(msg, t, t_monotonic, packet)
            else:
                for msg in mav.parse_buffer(data) or ():
                    self._dispatch(msg, t, t_monotonic)
        except OSError as e:  # serial.SerialException included
            self._lose(DeviceGoneError(f"{self.url}: read failed: {e}"))
        except Exception as e:  # DeviceGoneError from a reply we sent, or a bug in a callback
            self._lose(e)

    def _reader_thread(self, conn: Any, loop: asyncio.AbstractEventLoop, stop: threading.Event) -> None:
        """Reader thread: poll the non-blocking connection, hand messages to the loop in order."""
        while not stop.is_set():
            try:
                with self._lock:
                    msg = conn.recv_msg()
            except Exception as e:
                error = DeviceGoneError(f"{self.url}: read failed: {e}")
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._lose, error)
                return
            if msg is None:
                stop.wait(_READER_POLL_S)
                continue
            try:
                loop.call_soon_threadsafe(self._dispatch_if_current, conn, msg, clock.now(), time.monotonic())
            except RuntimeError:  # the event loop is closed
                return

    def _dispatch_if_current(self, conn: Any, msg: MavMessage, t: float, t_monotonic: float) -> None:
        """Dispatch a message the reader thread read, unless its connection has ended meanwhile."""
        if conn is self._conn:
            try:
                self._dispatch(msg, t, t_monotonic)
            except Exception as e:
                self._lose(e)

    def _dispatch(self, msg: MavMessage, t: float, t_monotonic: float, packet: bytes | None = None) -> None:
        """One parsed message (``packet``: its bytes, None to take them from ``msg``): count it, update the link
        state, pass it on."""
        counters = self._counters
        if msg.get_type() == "BAD_DATA":
            counters["bad_data"] += 1
            conn = self._conn
            if conn is not None:
                counters["signature_rejects"] = conn.mav.signing.reject_count
            return
        counters["messages"] += 1
        self._reconnect.data(t, t_monotonic)
        if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == self.fc_component_id:
            self._handle_fc(msg, t, t_monotonic)
        self._on_message(t, msg, bytes(msg.get_msgbuf()) if packet is None else packet)

    def _handle_fc(self, msg: MavMessage, t: float, t_monotonic: float) -> None:
        """A message from the FC through the session; act on what it answers."""
        session = self.session
        for action in session.on_message(t, msg, t_monotonic):
            if isinstance(action, Send):
                self.send(action.msg)
            elif isinstance(action, FcHeard):
                _log.info("flight controller heartbeat", url=self.url)
            elif isinstance(action, LinkUp):
                if self._on_link_up is not None:
                    self._on_link_up()
            elif isinstance(action, FcRebooted):
                _log.warning("flight controller reboot detected", url=self.url, reason=action.reason)
                if self._on_fc_reboot is not None:
                    self._on_fc_reboot(action.reason)
            elif isinstance(action, RateRefused):
                _log.warning("message rate refused", url=self.url, msg_id=action.msg_id, rate_hz=action.rate_hz,
                             result=action.result)
        wake = self._wake
        if wake is not None and session.next_poll() < self._upkeep_due:
            wake.set()  # a rate request became due sooner than the upkeep task would wake

    # -- periodic tasks -------------------------------------------------------------------------

    async def _upkeep(self) -> None:
        """Send what the session has due (HEARTBEAT, TIMESYNC, rate requests), then sleep until its next due
        time or until :meth:`_handle_fc` wakes us."""
        session, wake = self.session, self._wake
        assert wake is not None
        while True:
            for msg in session.poll(clock.now(), time.monotonic()):
                self.send(msg)
            wake.clear()
            due = self._upkeep_due = session.next_poll()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(max(0.0, due - time.monotonic())):
                    await wake.wait()

    async def _watchdog(self) -> None:
        """FC heartbeat supervision; on a serial link its loss ends the connection."""
        session = self.session
        while True:
            await asyncio.sleep(_WATCHDOG_S)
            now = time.monotonic()
            silent_s = session.heartbeat_lost(now)
            if silent_s is not None:
                _log.warning("flight controller heartbeat lost", url=self.url, silent_s=round(silent_s, 1))
            last = session.last_fc_heartbeat
            since = now - max(self._connected_at, last if last is not None else 0.0)
            if not self._network and since > HEARTBEAT_TIMEOUT_S:
                raise DeviceGoneError(f"{self.url}: no flight-controller heartbeat for {since:.1f} s")
