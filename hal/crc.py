"""CRC-8 SAE J1850 and the E2E CRC of the safety frames (AUTOSAR E2E profile 1 layout).

The safety frames (the DBC messages with ``crc`` and ``counter`` signals) carry the CRC in byte 0
and a 4-bit rolling counter in the low nibble of byte 1. The CRC is CRC-8 SAE J1850 (poly 0x1D,
init 0xFF, xor-out 0xFF; check value 0x4B for ``b"123456789"``) over the data id, then bytes 1..7.
The data id is the 11-bit arbitration id as two bytes, low byte first, then high byte (as profile
1's ``DATAID_BOTH`` mode). Because the id is in the CRC, a frame whose id bits are corrupted into
another valid id fails the CRC.
"""
from __future__ import annotations


def _make_crc_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF
_CRC_TABLE = _make_crc_table(CRC8_POLY)


def crc8_j1850(data: bytes, init: int = CRC8_INIT, xor_out: int = CRC8_XOR_OUT) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, no reflection).

    Parameters
    ----------
    data : bytes
        The bytes to protect.
    init, xor_out : int
        Start value and final xor (0xFF, 0xFF for SAE J1850).

    Returns
    -------
    int
        The CRC, 0..255 (0x4B for ``b"123456789"``).
    """
    crc = init
    table = _CRC_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ xor_out


def data_id_bytes(arbitration_id: int) -> bytes:
    """The data id the E2E CRC covers first: the arbitration id, low byte then high byte."""
    return bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF))


_CRC_PREFIX: dict[int, int] = {}


def crc_prefix(arbitration_id: int) -> int:
    """The CRC state after the data id of ``arbitration_id`` (cached), to finish with :func:`crc_tail`."""
    state = _CRC_PREFIX.get(arbitration_id)
    if state is None:
        state = CRC8_INIT
        for b in data_id_bytes(arbitration_id):
            state = _CRC_TABLE[state ^ b]
        _CRC_PREFIX[arbitration_id] = state
    return state


def e2e_crc(arbitration_id: int, data: bytes) -> int:
    """The E2E CRC of a safety frame: CRC-8 J1850 over the data id, then ``data[1:]``.

    Parameters
    ----------
    arbitration_id : int
        The frame's 11-bit id (the data id).
    data : bytes
        The full payload; byte 0 (the CRC itself) is skipped.

    Returns
    -------
    int
        The CRC that belongs in byte 0.
    """
    crc = crc_prefix(arbitration_id)
    table = _CRC_TABLE
    for b in data[1:]:
        crc = table[crc ^ b]
    return crc ^ CRC8_XOR_OUT


def crc_tail(c: int, d: bytes, t: tuple[int, ...] = _CRC_TABLE) -> int:
    """Finish the E2E CRC of an 8-byte payload from state ``c`` (:func:`crc_prefix`) over ``d[1:8]`` (unrolled)."""
    c = t[c ^ d[1]]
    c = t[c ^ d[2]]
    c = t[c ^ d[3]]
    c = t[c ^ d[4]]
    c = t[c ^ d[5]]
    c = t[c ^ d[6]]
    c = t[c ^ d[7]]
    return c ^ CRC8_XOR_OUT
