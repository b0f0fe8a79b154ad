"""Sans-I/O codec for the Sensirion SFM3000 mass-flow meter on I2C (protocols.md section 2).

Commands are 16-bit codes written MSB first. Every read-back word is 2 bytes, big-endian,
followed by a CRC-8 (polynomial 0x31, init 0x00, MSB first, no final XOR) over those 2 bytes.
Flow in standard litres per minute: ``slm = (raw - offset) / scale`` (32000 / 140 for air).

A read of ``FF FF`` is never a measurement: it is what the bus returns when the sensor does
not drive it (the first, invalid read after start; the datasheet's flow word has bits 1:0
always 0, which 0xFFFF violates). :func:`decode_measurement` reports it as
:class:`InvalidReadError` (a :class:`DecodeError`) whatever the CRC byte says; note that
``FF FF FF`` would fail the CRC anyway (CRC-8 of ``FF FF`` is 0x2D).
"""

from __future__ import annotations

from dataclasses import dataclass

from quadlocd.core.errors import DecodeError
from quadlocd.core.events import FlowEvent

I2C_ADDRESS = 0x40
"""7-bit bus address."""

CMD_START_CONTINUOUS = bytes((0x10, 0x00))
"""0x1000: start continuous flow measurement (then just keep reading 3 bytes)."""
CMD_SOFT_RESET = bytes((0x20, 0x00))
"""0x2000: soft reset (about 80 ms)."""
CMD_SERIAL_NUMBER = bytes((0x31, 0xAE))
"""0x31AE: serial number; 6 bytes (SFM-I2C) or the high word only (SFM-SAMPLE)."""
CMD_SERIAL_NUMBER_LOW = bytes((0x31, 0xAF))
"""0x31AF: serial number low word (SFM-SAMPLE)."""

OFFSET_AIR = 32000.0
"""Raw value at zero flow (SFM3000)."""
SCALE_AIR = 140.0
"""Raw counts per slm for air / N2 (SFM3000)."""

WORD_LEN = 3
"""One read-back word: MSB, LSB, CRC-8."""

_INVALID_WORD = 0xFFFF


class InvalidReadError(DecodeError):
    """The sensor returned the all-ones pattern: no measurement (e.g. the first read)."""


def _crc8_table() -> bytes:
    """CRC-8 (polynomial 0x31, MSB first) of each single byte value: the bitwise loop, done once."""
    table = bytearray(256)
    for value in range(256):
        crc = value
        for _ in range(8):
            crc = ((crc << 1) ^ 0x31) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table[value] = crc
    return bytes(table)


_CRC8_TABLE = _crc8_table()


def crc8(data: bytes) -> int:
    """Sensirion SF05 CRC-8: polynomial 0x31, init 0x00, MSB first, no final XOR (table-driven)."""
    crc = 0
    for byte in data:
        crc = _CRC8_TABLE[crc ^ byte]
    return crc


def _encode_word(word: int) -> bytes:
    if not 0 <= word <= 0xFFFF:
        raise ValueError(f"SFM3000 word {word} out of range 0..65535")
    data = word.to_bytes(2, "big")
    return data + bytes((crc8(data),))


def _decode_word(data: bytes) -> int:
    """Check length and CRC of one 3-byte read; return the 16-bit word."""
    if len(data) != WORD_LEN:
        raise DecodeError(f"SFM3000 read of {len(data)} bytes, expected {WORD_LEN}")
    msb, lsb, got = data
    crc = _CRC8_TABLE[_CRC8_TABLE[msb] ^ lsb]  # crc8(data[:2])
    if crc != got:
        raise DecodeError(f"SFM3000 CRC mismatch: got 0x{got:02x}, computed 0x{crc:02x}")
    return msb << 8 | lsb


def encode_measurement(raw: int) -> bytes:
    """The 3 bytes the sensor sends for flow word ``raw`` (MSB, LSB, CRC-8); for the simulator."""
    return _encode_word(raw)


def decode_measurement(data: bytes) -> int:
    """Raw flow word (counts) of one 3-byte read.

    Raises :class:`InvalidReadError` for ``FF FF xx`` and :class:`DecodeError` for a wrong
    length or a CRC mismatch.
    """
    if len(data) == WORD_LEN and data[0] == data[1] == 0xFF:
        raise InvalidReadError("SFM3000 returned FF FF: no valid measurement")
    return _decode_word(data)


def raw_to_slm(raw: int, offset: float = OFFSET_AIR, scale: float = SCALE_AIR) -> float:
    """Flow in standard litres per minute (positive along the sensor arrow) from raw counts."""
    return (raw - offset) / scale


def decode_serial_number(high: bytes, low: bytes | None = None) -> int:
    """32-bit serial number from either read variant ([C] in protocols.md section 7).

    ``high`` alone: the 6-byte read after 0x31AE (word 31:16, CRC, word 15:0, CRC; SFM-I2C).
    ``high`` and ``low``: the 3-byte reads after 0x31AE (bits 31:16) and 0x31AF (bits 15:0;
    SFM-SAMPLE). Raises :class:`DecodeError` on a wrong length or a CRC mismatch.
    """
    if low is None:
        if len(high) != 2 * WORD_LEN:
            raise DecodeError(f"SFM3000 serial-number read of {len(high)} bytes, expected 6")
        high, low = high[:WORD_LEN], high[WORD_LEN:]
    return _decode_word(high) << 16 | _decode_word(low)


@dataclass(slots=True)
class Sfm3000Stats:
    """Counters of a :class:`Sfm3000Decoder`: ``reads`` counts every read fed, good or bad."""

    reads: int = 0
    crc_errors: int = 0
    length_errors: int = 0
    invalid_reads: int = 0


class Sfm3000Decoder:
    """Turns 3-byte reads (live, or TUNNEL payload 0xA002 in replay) into flow events."""

    def __init__(self, offset: float = OFFSET_AIR, scale: float = SCALE_AIR) -> None:
        self.offset = offset
        self.scale = scale
        self.stats = Sfm3000Stats()

    def feed(self, data: bytes, t: float) -> FlowEvent | None:
        """Flow event at estimation time ``t`` (s), or None (counted) for a bad or invalid read."""
        self.stats.reads += 1
        if len(data) != WORD_LEN:
            self.stats.length_errors += 1
            return None
        try:
            raw = decode_measurement(data)
        except InvalidReadError:
            self.stats.invalid_reads += 1
            return None
        except DecodeError:  # the length is right, so the CRC is wrong
            self.stats.crc_errors += 1
            return None
        return FlowEvent(t=t, flow_slm=raw_to_slm(raw, self.offset, self.scale), raw=raw)
