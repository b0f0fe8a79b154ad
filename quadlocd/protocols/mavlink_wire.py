"""MAVLink packet framing: the one home of the wire format (protocols.md §6.1), sans I/O.

A MAVLink 1 packet is ``FE len seq sysid compid msgid payload crc``; a MAVLink 2 packet is
``FD len incompat compat seq sysid compid msgid[3] payload crc`` (the id little-endian), followed
by a 13-byte signature when incompat flag 0x01 is set. The CRC is MAVLink's X.25 (CRC-16/MCRF4XX)
over the bytes after the magic up to the end of the payload, then the type's CRC extra byte; it
is sent low byte first. MAVLink 2 drops the trailing zero bytes of a payload (one byte stays).

This module holds:

- the header, length and CRC checks (:func:`packet_length`, :func:`packet_header`, :func:`crc_offset`,
  :func:`crc_ok`);
- the decoding by template: a *plain* type (no array or string field: the IMU, barometer,
  attitude, clock and heartbeat messages) is unpacked by its precompiled ``struct`` and built
  from the attributes of its first message instead of through pymavlink's constructor
  (:func:`decode_plain`, the object pymavlink's decoder gives, at a third of its cost), or read
  into a named tuple (:func:`packet_fields`); the tlog reader and the live link both decode so;
- the TUNNEL packing of the companion's devices (interfaces.md section 2): :func:`tunnel_packets`
  and the message builders, :func:`tunnel_payload`, :func:`untunnel_packet`, :func:`untunnel`.

Callers check the CRC (:func:`crc_ok`) before decoding; decoding never verifies signatures.
"""

from __future__ import annotations

import struct
from collections import namedtuple
from dataclasses import dataclass
from typing import Any, Final

from fastcrc.crc16 import mcrf4xx as crc16_mcrf4xx  # MAVLink's X.25 CRC, compiled (a pymavlink dependency)
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.errors import DecodeError
from quadlocd.protocols.mavlink import MavMessage

MAGIC_V1: Final = 0xFE
MAGIC_V2: Final = 0xFD
HEADER_V1: Final = 6
"""MAVLink 1 header bytes: magic, len, seq, sysid, compid, msgid."""
HEADER_V2: Final = 10
"""MAVLink 2 header bytes: magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)."""
CRC_LEN: Final = 2
SIGNATURE_LEN: Final = 13
IFLAG_SIGNED: Final = 0x01
"""The only MAVLink 2 incompat flag: a signature follows the CRC."""
MAX_PACKET_LEN: Final = HEADER_V2 + 255 + CRC_LEN + SIGNATURE_LEN
"""The longest packet, bytes (a signed MAVLink 2 one with a 255-byte payload)."""
V2_OVERHEAD: Final = HEADER_V2 + CRC_LEN
"""Bytes of an unsigned MAVLink 2 packet besides its payload."""

_MAVLINK_MAP = mavlink2.mavlink_map


# --------------------------------------------------------------------------------------------
# Header, length and CRC


def packet_length(buf: bytes | bytearray, offset: int = 0) -> int | None:
    """Length (bytes) of the packet whose header starts at ``offset`` (3 bytes needed), or None if none can.

    None for a byte that is no magic and for MAVLink 2 incompat flags other than "signed".
    """
    magic = buf[offset]
    if magic == MAGIC_V1:
        return HEADER_V1 + buf[offset + 1] + CRC_LEN
    if magic == MAGIC_V2:
        flags = buf[offset + 2]
        if flags & ~IFLAG_SIGNED:
            return None
        return HEADER_V2 + buf[offset + 1] + CRC_LEN + (SIGNATURE_LEN if flags else 0)
    return None


def packet_msg_id(buf: bytes | bytearray, offset: int = 0) -> int:
    """Message id of the MAVLink 1 or 2 packet whose header starts at ``offset``."""
    if buf[offset] == MAGIC_V2:
        return buf[offset + 7] | buf[offset + 8] << 8 | buf[offset + 9] << 16
    return buf[offset + 5]


def packet_header(packet: bytes) -> tuple[int, int, int]:
    """``(message id, system id, component id)`` of one MAVLink v1 or v2 packet."""
    if packet[0] == MAGIC_V1:
        return packet[5], packet[3], packet[4]
    return packet[7] | packet[8] << 8 | packet[9] << 16, packet[5], packet[6]


def checksum(body: bytes | bytearray, crc_extra: bytes) -> int:
    """The X.25 CRC of a packet's ``body`` (its bytes after the magic, to the payload's end) and CRC extra byte."""
    return crc16_mcrf4xx(crc_extra, crc16_mcrf4xx(body))


def crc_offset(buf: bytes | bytearray, offset: int = 0) -> int:
    """Offset in ``buf`` of the CRC (the payload's end) of the MAVLink 1 or 2 packet whose header is at ``offset``."""
    return offset + (HEADER_V2 if buf[offset] == MAGIC_V2 else HEADER_V1) + buf[offset + 1]


def crc_ok(buf: bytes | bytearray, start: int, body_end: int, crc_extra: bytes) -> bool:
    """Whether the whole packet whose magic is at ``start`` in ``buf`` and whose CRC is at ``body_end``
    (:func:`crc_offset`) carries the right CRC for its type's ``crc_extra`` (:attr:`WireType.crc_extra`); the
    signature of a signed packet is not checked."""
    # checksum() written out: one call less for each record of a replay
    return crc16_mcrf4xx(crc_extra, crc16_mcrf4xx(buf[start + 1 : body_end])) == buf[body_end] | buf[body_end + 1] << 8


# --------------------------------------------------------------------------------------------
# Decoding by template


@dataclass(slots=True, eq=False)
class WireType:
    """What framing and decoding need of one message id of the ardupilotmega dialect (:func:`wire_type`)."""

    msg_id: int
    cls: type[MavMessage]
    crc_extra: bytes
    """The type's CRC extra, as the one byte :func:`crc_ok` ends the CRC with."""
    plain: bool
    """No array or string field: :func:`decode_plain` and :func:`packet_fields` read the type."""
    unpacker: struct.Struct
    order: tuple[int, ...] | None
    """Wire position of each constructor argument (None: the same order)."""
    template: dict[str, Any] | None = None
    """What the type's constructor sets besides the fields (from its first message): later messages of the
    type are built from it and their fields without running the constructor."""
    view: type[tuple[Any, ...]] | None = None
    """The named tuple :func:`packet_fields` returns (made on first use)."""


_WIRE_TYPES: dict[int, WireType | None] = {}


def wire_type(msg_id: int) -> WireType | None:
    """The :class:`WireType` of a message id (cached), or None for an id the dialect does not know."""
    try:
        return _WIRE_TYPES[msg_id]
    except KeyError:
        pass
    cls = _MAVLINK_MAP.get(msg_id)
    wt = None
    if cls is not None:
        plain = sum(cls.lengths) == len(cls.lengths) and not any(c in cls.unpacker.format for c in "sc")
        order = tuple(cls.orders)
        wt = WireType(
            msg_id,
            cls,
            bytes((cls.crc_extra,)),
            plain,
            cls.unpacker,
            None if order == tuple(range(len(order))) else order,
        )
    _WIRE_TYPES[msg_id] = wt
    return wt


def plain_type(msg_id: int) -> WireType | None:
    """The :class:`WireType` of a known id of a plain type (no array or string field), else None."""
    wt = wire_type(msg_id)
    return wt if wt is not None and wt.plain else None


def _fields(packet: bytes, start: int, wt: WireType) -> tuple[Any, ...]:
    """The field values of a plain-type packet whose payload starts at ``start``, in constructor order."""
    length = packet[1]
    unpacker = wt.unpacker
    if length >= unpacker.size:
        fields = unpacker.unpack_from(packet, start)
    else:  # MAVLink 2 truncates trailing zero bytes of the payload
        fields = unpacker.unpack(packet[start : start + length] + bytes(unpacker.size - length))
    order = wt.order
    return fields if order is None else tuple([fields[k] for k in order])


def decode_plain(packet: bytes, wt: WireType) -> MavMessage:
    """What ``MAVLink.decode`` returns for a CRC-checked, unsigned packet of the plain type ``wt`` (same
    attributes)."""
    v2 = packet[0] == MAGIC_V2
    start = HEADER_V2 if v2 else HEADER_V1
    fields = _fields(packet, start, wt)
    cls = wt.cls
    if wt.template is None:
        msg = cls(*fields)
        wt.template = {k: v for k, v in msg.__dict__.items() if k not in cls.fieldnames}
        attrs = msg.__dict__
    else:
        msg = object.__new__(cls)
        attrs = dict(zip(cls.fieldnames, fields, strict=True))
        attrs.update(wt.template)
    length = packet[1]
    msgbuf = bytearray(packet)
    end = start + length
    attrs["_signed"] = False
    attrs["_msgbuf"] = msgbuf
    attrs["_payload"] = msgbuf[6:-CRC_LEN]  # as pymavlink sets it (from byte 6 for v1 and v2 alike)
    attrs["_crc"] = packet[end] | packet[end + 1] << 8
    header = mavlink2.MAVLink_header
    if v2:
        attrs["_header"] = header(wt.msg_id, packet[2], packet[3], length, packet[4], packet[5], packet[6])
    else:
        attrs["_header"] = header(wt.msg_id, 0, 0, length, packet[2], packet[3], packet[4])
    msg.__dict__ = attrs
    return msg


def _fields_type(cls: type[MavMessage]) -> type[tuple[Any, ...]]:
    """A named tuple of ``cls``'s fields (pymavlink's names and order) with ``get_type`` and ``get_fieldnames``."""
    name: str = cls.msgname
    names: list[str] = list(cls.fieldnames)

    def get_type(self: tuple[Any, ...]) -> str:
        return name

    def get_fieldnames(self: tuple[Any, ...]) -> list[str]:
        return names

    base = namedtuple(name, names)  # type: ignore[misc]  # the names come from the dialect
    return type(name, (base,), {"__slots__": (), "get_type": get_type, "get_fieldnames": get_fieldnames})


def packet_fields(packet: bytes) -> MavMessage | None:
    """The fields of one CRC-checked packet of a plain type (no array or string field), without a pymavlink object.

    A named tuple whose attributes are the message's fields, valued as ``MAVLink.decode`` gives them,
    with ``get_type()`` and ``get_fieldnames()`` as pymavlink's; None for other types and unknown ids.
    The sender's ids are in the header (:func:`packet_header`).
    """
    v2 = packet[0] == MAGIC_V2
    wt = plain_type(packet[7] | packet[8] << 8 | packet[9] << 16 if v2 else packet[5])
    if wt is None:
        return None
    view = wt.view
    if view is None:
        view = wt.view = _fields_type(wt.cls)
    return tuple.__new__(view, _fields(packet, HEADER_V2 if v2 else HEADER_V1, wt))


# --------------------------------------------------------------------------------------------
# TUNNEL wrapping of companion devices

PAYLOAD_MARVELMIND: Final = 40961
"""TUNNEL payload_type 0xA001: bytes read from the Marvelmind serial port, as read."""

PAYLOAD_SFM3000: Final = 40962
"""TUNNEL payload_type 0xA002: one SFM3000 read (data MSB, data LSB, CRC-8)."""

TUNNEL_MAX_PAYLOAD: Final = 128
"""Size of the TUNNEL payload array, bytes."""

SFM3000_READ_LEN: Final = 3

TUNNEL_ID: Final = mavlink2.MAVLINK_MSG_ID_TUNNEL
"""MAVLink message id of TUNNEL (385)."""

TUNNEL_KEY: Final = slice(5, 12)
"""Bytes of a MAVLink 2 TUNNEL packet that name its sender and device: system id, component id, message id
(3 bytes), payload_type (2 bytes, little-endian); see :func:`tunnel_key`."""

_TUNNEL_FIELDS = struct.Struct("<HBBB")  # payload_type, target_system, target_component, payload_length
_TUNNEL_FIELDS_LEN: Final = 5
_TUNNEL_DATA: Final = HEADER_V2 + _TUNNEL_FIELDS_LEN
"""Offset of the payload bytes in a MAVLink 2 TUNNEL packet."""
_TUNNEL_LENGTH_AT: Final = _TUNNEL_DATA - 1
"""Offset of payload_length in a MAVLink 2 TUNNEL packet."""
_TUNNEL_CRC_EXTRA = bytes((mavlink2.MAVLink_tunnel_message.crc_extra,))
_TUNNEL_ID_BYTES = TUNNEL_ID.to_bytes(3, "little")


def _tunnel(payload_type: int, data: bytes) -> MavMessage:
    padded = list(data) + [0] * (TUNNEL_MAX_PAYLOAD - len(data))
    return mavlink2.MAVLink_tunnel_message(0, 0, payload_type, len(data), padded)


def tunnel_messages_for_serial(data: bytes) -> list[MavMessage]:
    """TUNNEL messages (:data:`PAYLOAD_MARVELMIND`) carrying ``data`` in order, 1..128 bytes each."""
    return [
        _tunnel(PAYLOAD_MARVELMIND, data[i : i + TUNNEL_MAX_PAYLOAD]) for i in range(0, len(data), TUNNEL_MAX_PAYLOAD)
    ]


def tunnel_message_for_sfm3000(read3: bytes) -> MavMessage:
    """The TUNNEL message (:data:`PAYLOAD_SFM3000`) of one 3-byte SFM3000 read (MSB, LSB, CRC-8)."""
    if len(read3) != SFM3000_READ_LEN:
        raise ValueError(f"an SFM3000 read is {SFM3000_READ_LEN} bytes, got {len(read3)}")
    return _tunnel(PAYLOAD_SFM3000, read3)


def tunnel_packets(seq: int, system_id: int, component_id: int, payload_type: int, data: bytes) -> list[bytes]:
    """The unsigned MAVLink 2 TUNNEL packets carrying ``data`` (1..128 bytes each), sequence numbers
    from ``seq``: byte for byte what pymavlink packs, without building message objects (the daemon
    records every device read this way)."""
    out = []
    for k, i in enumerate(range(0, len(data), TUNNEL_MAX_PAYLOAD)):
        chunk = data[i : i + TUNNEL_MAX_PAYLOAD]
        payload = (_TUNNEL_FIELDS.pack(payload_type, 0, 0, len(chunk)) + chunk).rstrip(b"\0") or b"\0"
        body = bytes((len(payload), 0, 0, (seq + k) & 0xFF, system_id, component_id)) + _TUNNEL_ID_BYTES + payload
        out.append(bytes((MAGIC_V2,)) + body + checksum(body, _TUNNEL_CRC_EXTRA).to_bytes(2, "little"))
    return out


def tunnel_key(system_id: int, component_id: int, payload_type: int) -> bytes:
    """The :data:`TUNNEL_KEY` bytes of the MAVLink 2 TUNNEL packets of ``payload_type`` from these ids (0..255)."""
    return bytes((system_id, component_id)) + _TUNNEL_ID_BYTES + payload_type.to_bytes(2, "little")


def tunnel_payload(packet: bytes) -> bytes | None:
    """The ``payload_length`` payload bytes of a CRC-checked MAVLink 2 TUNNEL packet (the trailing zeros
    MAVLink 2 dropped put back); None if its fields are cut short or payload_length exceeds 128.

    The fast path of a recording's device reads: the caller has matched :data:`TUNNEL_KEY`.
    """
    n = packet[1]
    if n < _TUNNEL_FIELDS_LEN or (length := packet[_TUNNEL_LENGTH_AT]) > TUNNEL_MAX_PAYLOAD:
        return None
    if length + _TUNNEL_FIELDS_LEN <= n:
        return packet[_TUNNEL_DATA : _TUNNEL_DATA + length]
    data = packet[_TUNNEL_DATA : HEADER_V2 + n]
    return data + bytes(length - len(data))


def untunnel_packet(packet: bytes) -> tuple[int, bytes] | None:
    """Like :func:`untunnel`, straight from a CRC-checked v2 TUNNEL packet (None for other packets).

    MAVLink 2 drops trailing zero bytes of the payload, so the fields are read from the payload
    padded back with zeros. Raises :class:`DecodeError` when payload_length exceeds 128.
    """
    if packet[0] != MAGIC_V2 or packet_msg_id(packet) != TUNNEL_ID:
        return None
    body_end = HEADER_V2 + packet[1]
    if body_end - HEADER_V2 >= _TUNNEL_FIELDS_LEN:
        payload_type, _, _, length = _TUNNEL_FIELDS.unpack_from(packet, HEADER_V2)
    else:
        head = packet[HEADER_V2:body_end]
        payload_type, _, _, length = _TUNNEL_FIELDS.unpack(head + bytes(_TUNNEL_FIELDS_LEN - len(head)))
    if length > TUNNEL_MAX_PAYLOAD:
        raise DecodeError(f"TUNNEL payload_length {length} exceeds {TUNNEL_MAX_PAYLOAD}")
    data = bytes(packet[_TUNNEL_DATA : min(_TUNNEL_DATA + length, body_end)])
    if len(data) < length:  # trailing zeros truncated by MAVLink 2
        data += bytes(length - len(data))
    return payload_type, data


def untunnel(msg: MavMessage) -> tuple[int, bytes] | None:
    """(payload_type, the first payload_length payload bytes) of a TUNNEL message; None for others.

    Raises :class:`DecodeError` for a TUNNEL whose payload_length exceeds 128.
    """
    if msg.get_msgId() != TUNNEL_ID:
        return None
    length = int(msg.payload_length)
    if length > TUNNEL_MAX_PAYLOAD:
        raise DecodeError(f"TUNNEL payload_length {length} exceeds {TUNNEL_MAX_PAYLOAD}")
    return int(msg.payload_type), bytes(msg.payload[:length])
