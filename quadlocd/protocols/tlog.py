"""The recording format (interfaces.md section 2): MAVLink telemetry logs (``.tlog``).

A tlog is a sequence of records: an 8-byte big-endian UNIX time in µs, then one complete
MAVLink v1 or v2 packet (protocols.md §6.1). There is no file header.

Timestamps: like pymavlink's own writer, :class:`TlogWriter` clears the low 2 bits of each
timestamp (``t_usec & ~3``). pymavlink's reader returns those bits as ``msg._link``, the link
index MAVProxy and MAVExplorer use for multi-link logs, so a recording stays "link 0" in those
tools; the price is a 4 µs resolution (a stored time is the given one rounded down to a
multiple of 4 µs). :class:`TlogReader` returns the stored 8-byte value unchanged.

This module holds the records, their time and the resynchronisation over damage; the packets
themselves (header, length and CRC checks, decoding by template, and the TUNNEL messages that
carry the companion's devices) are :mod:`quadlocd.protocols.mavlink_wire`'s.

pymavlink chooses its dialect from the first packet of a file: after a MAVLink 1 first packet
it decodes with the v1 dialect, which lacks TUNNEL (it shows UNKNOWN_385). Recordings that
carry TUNNEL messages should therefore begin with a MAVLink 2 packet (e.g. our HEARTBEAT).
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from enum import Enum, auto
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Final, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.errors import InputError
from quadlocd.protocols.mavlink import MAVLink, MavMessage, new_mav
from quadlocd.protocols.mavlink_wire import (
    CRC_LEN,
    HEADER_V2,
    MAGIC_V1,
    MAGIC_V2,
    MAX_PACKET_LEN,
    WireType,
    crc_offset,
    crc_ok,
    decode_plain,
    packet_length,
    packet_msg_id,
    plain_type,
    wire_type,
)

_TIME_LEN = 8
_MAX_RECORD = _TIME_LEN + MAX_PACKET_LEN
_LOOKAHEAD = _MAX_RECORD + _TIME_LEN + 3  # one whole record plus the start of the next

_UNIX_MAX_USEC = 4_102_444_800_000_000  # 2100-01-01T00:00:00Z
_WINDOW_USEC = 3 * 24 * 3600 * 1_000_000  # pymavlink's scan_timestamp window: 3 days
_MARKERS = re.compile(b"[\xfd\xfe]")
_CHUNK = 1 << 16
_TIME = struct.Struct(">Q")
_FAST_HEADER = struct.Struct(">QBBB4x3s")
"""What the reader's fast path needs of a record: time, then the MAVLink 2 magic, length, incompat flags and the
message id's 3 bytes (little-endian; compat flags, sequence and sender ids skipped)."""
_UNSEEN: Final[Any] = object()


# --------------------------------------------------------------------------------------------
# Writing


class TlogWriter:
    """Writes tlog records to a path (created or truncated) or to an open binary file.

    Timestamps are UNIX µs and must be non-decreasing (recordings are in time order); a
    call with an earlier timestamp than the previous one raises ValueError. :meth:`close`
    closes the file only if the writer opened it.
    """

    def __init__(self, path_or_file: str | os.PathLike[str] | BinaryIO) -> None:
        if isinstance(path_or_file, (str, os.PathLike)):
            self._file: BinaryIO = open(path_or_file, "wb")  # noqa: SIM115 (closed in close())
            self._owned = True
        else:
            self._file = path_or_file
            self._owned = False
        self._last_t_usec = -1

    def write_packet(self, t_usec: int, packet: bytes) -> None:
        """Append one record: ``t_usec`` (UNIX µs, stored with the low 2 bits cleared) and a packet.

        ``packet`` must be exactly one complete MAVLink v1/v2 packet (checked from its header).
        """
        if not 0 <= t_usec < 1 << 64:
            raise ValueError(f"timestamp out of range for a tlog: {t_usec} µs")
        if t_usec < self._last_t_usec:
            raise ValueError(
                f"timestamp {t_usec} µs is earlier than the previous one ({self._last_t_usec} µs)"
            )
        length = packet_length(packet) if len(packet) >= 3 else None
        if length != len(packet):
            raise ValueError(f"not one complete MAVLink packet ({len(packet)} bytes, header says {length})")
        self._file.write(struct.pack(">Q", t_usec & ~3) + bytes(packet))
        self._last_t_usec = t_usec

    def write_message(self, t_usec: int, msg: MavMessage, mav: MAVLink) -> bytes:
        """Pack ``msg`` with ``mav`` (its ids, sequence number, signing), append it, and return the packet.

        Like ``MAVLink.send``, this advances ``mav.seq``; the returned bytes can go on a link as they are.
        """
        packet: bytes = msg.pack(mav)
        self.write_packet(t_usec, packet)
        mav.seq = (mav.seq + 1) % 256
        return packet

    def flush(self) -> None:
        """Flush buffered records to the operating system."""
        self._file.flush()

    def close(self) -> None:
        """Flush, and close the file if this writer opened it."""
        self._file.flush()
        if self._owned:
            self._file.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Reading


class TlogRecord(NamedTuple):
    """One record: stored time (UNIX µs), the decoded message, the packet (a named tuple: cheap to make).

    ``msg`` is None for an unknown id, and for the ids the reader was asked to leave undecoded
    (``raw_ids``; their CRC has been checked all the same): the readers of
    :mod:`~quadlocd.protocols.mavlink_wire` take those packets directly.
    """

    t_usec: int
    msg: MavMessage | None
    packet: bytes


@dataclass(slots=True)
class TlogStats:
    """What a :class:`TlogReader` met.

    ``records``: records yielded (including unknown ids); ``unknown_ids``: of those, packets with a
    message id the ardupilotmega dialect does not know (CRC not checkable, ``msg`` None);
    ``bad_crc``: packets where a record was due (at the start or right after an accepted record)
    whose CRC (or decoding) failed, skipped by their header length or up to the intact record
    found inside them; ``skipped_bytes``: bytes not in any yielded record (garbage, bad-CRC
    packets, records cut short mid-file, stamps out of the time window; not the truncated tail);
    ``truncated``: 1 if the file ends inside a record.
    """

    records: int = 0
    bad_crc: int = 0
    skipped_bytes: int = 0
    truncated: int = 0
    unknown_ids: int = 0


class _Kind(Enum):
    OK = auto()
    JUMP = auto()  # CRC-checked, but stamped outside the time window of the last accepted record
    UNKNOWN_ID = auto()
    BAD_CRC = auto()
    NOT_A_RECORD = auto()
    INCOMPLETE = auto()


class TlogReader:
    """Streams the records of a tlog, resynchronising over damage; counters in :attr:`stats`.

    A record is an 8-byte timestamp that is plausible (within 3 days of the last accepted one,
    as pymavlink's reader requires; for the first record, before 2100) followed by a MAVLink v1
    or v2 packet (v2 incompat flags 0, or 0x01 = signed with 13 signature bytes, which are not
    verified) whose CRC checks against the ardupilotmega dialect. A CRC-checked record stamped
    outside that window (but before 2100: a clock step of the recording host, or a damaged
    earlier stamp) becomes the new time base when it is confirmed: a CRC-checked record stamped
    within 3 days of it starts within one maximal record (288 bytes) after its start.

    Right after an accepted record, a packet with a bad CRC (or an unknown message id, whose
    CRC cannot be checked) is skipped (or kept) by its header length if another record starts
    plausibly right after it or the file ends there, and no record the resynchronisation below
    would take starts inside it. Anywhere else the reader scans forward byte by byte for a
    CRC-checked record that is itself followed by a plausible record start (or, once some
    record has been accepted, by the end of the file or a tail too short for a record header),
    or confirmed by a later CRC-checked record within one maximal record. The file ending
    inside a record (a tail that can be the start of one, with no record to resynchronise on
    after its start) ends the iteration cleanly. Timestamps are returned as stored, in file order.

    The file is read in chunks with a bounded buffer; each iteration starts again from the
    beginning with fresh counters. :class:`InputError` is raised (naming the file) when it
    cannot be opened, and at the end of iteration when it held no valid record.
    """

    def __init__(self, path: str | os.PathLike[str], chunk_size: int = _CHUNK,
                 raw_ids: frozenset[int] = frozenset()) -> None:
        self.path = Path(path)
        self._raw_ids = raw_ids
        self._chunk_size = max(chunk_size, _LOOKAHEAD)
        self._mav = new_mav(0, 0)
        self._file: BinaryIO | None = None
        self._reset()
        try:
            with open(self.path, "rb"):
                pass
        except OSError as e:
            raise InputError(f"{self.path}: cannot read recording: {e.strerror or e}") from e

    def __iter__(self) -> Iterator[TlogRecord]:
        try:
            file = open(self.path, "rb")  # noqa: SIM115 (closed in the finally below)
        except OSError as e:
            raise InputError(f"{self.path}: cannot read recording: {e.strerror or e}") from e
        self._file = file
        self._reset()
        try:
            yield from self._records()
        except OSError as e:
            raise InputError(f"{self.path}: error reading recording: {e.strerror or e}") from e
        finally:
            file.close()
        if self.stats.records == 0:
            raise InputError(
                f"{self.path}: no valid tlog record (expected 8-byte big-endian UNIX µs timestamps "
                "each followed by a MAVLink packet)"
            )

    def _reset(self) -> None:
        self.stats = TlogStats()
        self._buf = b""
        self._base = 0  # file offset of self._buf[0]
        self._eof = False
        self._last_t: int | None = None  # timestamp of the last accepted record

    # -- buffer -----------------------------------------------------------------------------

    def _ensure(self, pos: int, n: int) -> int:
        """Make bytes [pos, pos + n) available if the file has them; return how many are.

        Bytes more than one record before ``pos`` may be dropped (the buffer stays bounded while
        the record just before ``pos`` stays readable).
        """
        keep = pos - _MAX_RECORD - self._base
        if keep > self._chunk_size:
            self._buf = self._buf[keep:]
            self._base += keep
        start = pos - self._base
        assert self._file is not None
        while len(self._buf) - start < n and not self._eof:
            chunk = self._file.read(self._chunk_size)
            if chunk:
                self._buf += chunk
            else:
                self._eof = True
        return len(self._buf) - start

    # -- classification ---------------------------------------------------------------------

    @staticmethod
    def _time_ok(lo: int, hi: int, ref: int | None) -> bool:
        """Whether some timestamp in [lo, hi] is plausible after a record stamped ``ref`` (None: first)."""
        if ref is None:
            return lo < _UNIX_MAX_USEC
        return lo <= ref + _WINDOW_USEC and hi >= ref - _WINDOW_USEC

    def _starts_record(self, i: int, n: int, ref: int | None) -> bool:
        """Whether the ``n`` bytes at buffer index ``i`` (possibly fewer than a header) can begin a record."""
        buf = self._buf
        k = min(n, _TIME_LEN)
        free_bits = 8 * (_TIME_LEN - k)
        lo = int.from_bytes(buf[i : i + k], "big") << free_bits
        if not self._time_ok(lo, lo | ((1 << free_bits) - 1), ref):
            return False
        if n > _TIME_LEN and buf[i + _TIME_LEN] not in (MAGIC_V1, MAGIC_V2):
            return False
        return not (n > _TIME_LEN + 2 and packet_length(buf, i + _TIME_LEN) is None)

    def _classify(self, pos: int) -> tuple[_Kind, int, int]:
        """(kind, record length, timestamp) of a record candidate at file offset ``pos`` (not at the end)."""
        buf = self._buf
        i = pos - self._base
        avail = len(buf) - i
        if avail < _LOOKAHEAD:
            avail = self._ensure(pos, _LOOKAHEAD)
            buf = self._buf
            i = pos - self._base
        if avail < _TIME_LEN + 3:
            # Too short for a header: what there is may still start a (truncated) record.
            return (_Kind.INCOMPLETE if self._starts_record(i, avail, self._last_t) else _Kind.NOT_A_RECORD), 0, 0
        # A whole header is there: _starts_record's checks written out, then the CRC. A stamp outside the
        # window (before 2100) is a JUMP if the CRC checks, else not a record.
        (t_usec,) = _TIME.unpack_from(buf, i)
        ref = self._last_t
        jump = not (t_usec < _UNIX_MAX_USEC if ref is None else ref - _WINDOW_USEC <= t_usec <= ref + _WINDOW_USEC)
        if jump and t_usec >= _UNIX_MAX_USEC:
            return _Kind.NOT_A_RECORD, 0, 0
        p = i + _TIME_LEN
        length = packet_length(buf, p)
        if length is None:
            return _Kind.NOT_A_RECORD, 0, 0
        total = _TIME_LEN + length
        if avail < total:
            return (_Kind.NOT_A_RECORD, 0, 0) if jump else (_Kind.INCOMPLETE, total, t_usec)
        wt = wire_type(packet_msg_id(buf, p))
        if wt is None:
            return (_Kind.NOT_A_RECORD, 0, 0) if jump else (_Kind.UNKNOWN_ID, total, t_usec)
        if not crc_ok(buf, p, crc_offset(buf, p), wt.crc_extra):
            return (_Kind.NOT_A_RECORD, 0, 0) if jump else (_Kind.BAD_CRC, total, t_usec)
        return (_Kind.JUMP if jump else _Kind.OK), total, t_usec

    def _followed_plausibly(self, pos: int, t_usec: int, allow_end: bool) -> bool:
        """Whether offset ``pos``, just after a record stamped ``t_usec``, starts another record.

        With ``allow_end``, the end of the file also counts, or a tail too short to hold a record
        header (junk, or the start of a truncated record).
        """
        avail = self._ensure(pos, _TIME_LEN + 3)
        if avail < _TIME_LEN + 3:
            return allow_end
        return self._starts_record(pos - self._base, avail, t_usec)

    def _candidates(self, p: int, end: int | None) -> Iterator[int]:
        """File offsets ``q`` from ``p`` on, before ``end`` (None: the end of the file), where the byte
        after 8 timestamp bytes is a MAVLink magic byte: the record candidates of a scan, in order.

        The caller may read at ``q`` between candidates; the buffer is refilled from ``q + 1`` after.
        """
        while end is None or p < end:
            avail = self._ensure(p, _LOOKAHEAD)
            if avail < _TIME_LEN + 3:
                return
            buf_end = self._base + len(self._buf)
            stop = buf_end if end is None else min(buf_end, end + _TIME_LEN)
            found = _MARKERS.search(self._buf, p - self._base + _TIME_LEN, stop - self._base)
            if found is None:
                if self._eof or stop < buf_end:
                    return
                p = buf_end - _TIME_LEN
                continue
            q = self._base + found.start() - _TIME_LEN
            yield q
            p = q + 1

    def _junk_to_end(self, pos: int) -> bool:
        """Whether no record candidate (a MAVLink magic byte after 8 bytes) starts from ``pos`` to the end."""
        return next(self._candidates(pos, None), None) is None

    def _confirmed_later(self, start: int, pos: int, t_usec: int) -> bool:
        """Whether a CRC-checked record stamped within the window of ``t_usec`` starts between ``pos`` (the
        end of a candidate that began at ``start``) and one maximal record after ``start``: garbage may
        follow a good record as well as precede it. The window keeps the candidate's bytes buffered."""
        saved = self._last_t
        self._last_t = t_usec  # _classify judges timestamps against the last accepted record
        try:
            return any(self._classify(q)[0] is _Kind.OK for q in self._candidates(pos, start + _MAX_RECORD))
        finally:
            self._last_t = saved

    def _scan(self, pos: int, end: int | None = None) -> int | None:
        """File offset of the next record after ``pos`` (and before ``end``, None: anywhere) to
        resynchronise on, or None if there is none.

        The candidate's CRC must check and the next record must start right after it (or, once a
        record has been accepted, the file may end there, or hold only junk in which no record could
        start), or a later CRC-checked record confirm it (:meth:`_confirmed_later`; the only way for a
        candidate outside the time window).
        """
        for q in self._candidates(pos + 1, end):
            kind, total, t_usec = self._classify(q)
            if kind is _Kind.OK and self._followed_plausibly(q + total, t_usec, self._last_t is not None):
                return q
            if kind is _Kind.OK and self._last_t is not None and self._junk_to_end(q + total):
                return q  # the last record, with junk after it in which no record could start
            if (kind is _Kind.OK or kind is _Kind.JUMP) and self._confirmed_later(q, q + total, t_usec):
                return q
        return None

    # -- records ----------------------------------------------------------------------------

    def _record(self, pos: int, total: int, t_usec: int, decode: bool) -> TlogRecord:
        i = pos - self._base
        packet = self._buf[i + _TIME_LEN : i + total]
        if decode:
            msg_id = packet_msg_id(packet)
            if msg_id not in self._raw_ids:
                plain = plain_type(msg_id)
                if plain is not None and (packet[0] == MAGIC_V1 or packet[2] == 0):
                    return TlogRecord(t_usec, decode_plain(packet, plain), packet)
                return TlogRecord(t_usec, self._mav.decode(bytearray(packet)), packet)
        return TlogRecord(t_usec, None, packet)

    def _fast_entry(self, msg_id: int) -> tuple[WireType, bool] | None:
        """(wire type, whether to decode it) of an id the fast path reads (one left raw, or of a plain type),
        else None."""
        wt = wire_type(msg_id)
        if wt is None:
            return None
        if msg_id in self._raw_ids:
            return wt, False
        return (wt, True) if wt.plain else None

    def _records(self) -> Iterator[TlogRecord]:
        stats = self.stats
        pos = 0
        fast: dict[bytes, tuple[WireType, bool] | None] = {}  # by the message id's 3 bytes
        make = tuple.__new__
        while True:
            # Fast path, the common case: right after an accepted record, a whole record is buffered and it
            # is an unsigned MAVLink 2 packet with a plausible time, a good CRC and an id left raw or of a
            # plain type (what _classify and _record would conclude, checked inline). Anything else takes
            # the general path.
            ref = self._last_t
            if ref is not None:
                buf = self._buf
                base = self._base
                i = pos - base
                last = len(buf) - _LOOKAHEAD
                while i <= last:
                    t_usec, magic, length, incompat, key = _FAST_HEADER.unpack_from(buf, i)
                    if magic != MAGIC_V2 or incompat or not ref - _WINDOW_USEC <= t_usec <= ref + _WINDOW_USEC:
                        break
                    entry = fast.get(key, _UNSEEN)
                    if entry is _UNSEEN:
                        entry = fast[key] = self._fast_entry(int.from_bytes(key, "little"))
                    if entry is None:
                        break
                    p = i + _TIME_LEN
                    body_end = p + HEADER_V2 + length
                    wt = entry[0]
                    if not crc_ok(buf, p, body_end, wt.crc_extra):
                        break
                    i = body_end + CRC_LEN
                    packet = buf[p:i]
                    stats.records += 1
                    ref = t_usec
                    pos = base + i
                    yield make(TlogRecord, (t_usec, decode_plain(packet, wt) if entry[1] else None, packet))
                self._last_t = ref
            if self._ensure(pos, 1) <= 0:
                return
            kind, total, t_usec = self._classify(pos)
            if kind is _Kind.JUMP and self._confirmed_later(pos, pos + total, t_usec):
                kind = _Kind.OK  # a clock step (or a damaged earlier stamp): the new time base
            if kind is _Kind.OK:
                try:
                    record = self._record(pos, total, t_usec, decode=True)
                except mavlink2.MAVError:
                    kind = _Kind.BAD_CRC
                else:
                    stats.records += 1
                    self._last_t = t_usec
                    pos += total
                    yield record
                    continue
            if kind is _Kind.INCOMPLETE:  # the file ends inside this record, unless a record follows after all
                found = self._scan(pos)
                if found is None:
                    stats.truncated = 1
                    return
                stats.skipped_bytes += found - pos
                pos = found
                continue
            if (kind is _Kind.BAD_CRC or kind is _Kind.UNKNOWN_ID) \
                    and self._followed_plausibly(pos + total, t_usec, True):
                inner = self._scan(pos, pos + total)  # a damaged length must not hide a record
                if inner is not None:
                    stats.bad_crc += int(kind is _Kind.BAD_CRC)
                    stats.skipped_bytes += inner - pos
                    pos = inner
                elif kind is _Kind.UNKNOWN_ID:
                    stats.records += 1
                    stats.unknown_ids += 1
                    self._last_t = t_usec
                    record = self._record(pos, total, t_usec, decode=False)
                    pos += total
                    yield record
                else:
                    stats.bad_crc += 1
                    stats.skipped_bytes += total
                    pos += total
                continue
            found = self._scan(pos)
            if found is None:
                stats.skipped_bytes += self._base + len(self._buf) - pos
                return
            stats.skipped_bytes += found - pos
            pos = found


def read_tlog(path: str | os.PathLike[str]) -> Iterator[TlogRecord]:
    """Iterate over the records of a tlog (see :class:`TlogReader`, which also keeps counters)."""
    return iter(TlogReader(path))
