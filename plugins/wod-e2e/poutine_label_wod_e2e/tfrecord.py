"""TFRecord framing without TensorFlow: records, masked CRC32C, and recovery from a damaged header.

A TFRecord file is a plain concatenation of records (no file header)::

    uint64 length (little-endian) | uint32 masked_crc32c(length bytes) | data[length] | uint32 masked_crc32c(data)

Both CRCs are checked. Reading is positional (``os.pread``) so the index can jump straight to a
record and the scan can skip a record's data without reading it. A header whose length CRC fails
cannot be trusted to say where the next record starts, so :func:`next_valid_header` searches forward
for the next header whose length CRC holds *and* whose data CRC holds (a false match needs two
32-bit CRCs to agree by chance); one damaged header costs one record, not the rest of the shard.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass

import google_crc32c
import numpy as np

HEADER_SIZE = 12  # uint64 length + uint32 masked CRC of the length
FOOTER_SIZE = 4  # uint32 masked CRC of the data
_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
_SEARCH_CHUNK = 8 << 20
_MAX_RECORD = 1 << 32  # WOD-E2E records are ~2.3 MB; a header claiming 4 GiB or more is not a header


def crc32c(data: bytes | memoryview) -> int:
    """Plain CRC-32C (Castagnoli); ``crc32c(b"123456789") == 0xE3069283``."""
    return google_crc32c.value(bytes(data))


def masked_crc32c(data: bytes | memoryview) -> int:
    """TFRecord's masked CRC: rotate the CRC right by 15 bits, then add ``0xa282ead8`` (mod 2**32)."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def encode_record(data: bytes) -> bytes:
    """One framed record (used by the fixture generator and the tests)."""
    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", masked_crc32c(length)) + data + _FOOTER.pack(masked_crc32c(data))


class RecordError(ValueError):
    """A record that cannot be read: where it starts and why. A ValueError, so callers that decode
    images (the run, the dump) treat it as bad input rather than a crash."""

    def __init__(
        self, offset: int, reason: str, *, kind: str = "bad_record", length: int | None = None
    ) -> None:
        super().__init__(f"offset {offset}: {reason}")
        self.offset = offset
        self.reason = reason
        self.kind = kind  # truncated | length_crc | data_crc | bad_record
        self.length = length  # the length the header claimed, when it was readable


@dataclass(frozen=True, slots=True)
class RecordHeader:
    """A record whose length CRC holds: ``offset`` is where its header starts."""

    offset: int
    length: int

    @property
    def data_offset(self) -> int:
        return self.offset + HEADER_SIZE

    @property
    def end(self) -> int:
        return self.offset + HEADER_SIZE + self.length + FOOTER_SIZE


def pread_exact(fd: int, size: int, offset: int) -> bytes:
    """``os.pread`` until ``size`` bytes or end of file (pread may return short reads)."""
    chunks = []
    while size > 0:
        chunk = os.pread(fd, size, offset)
        if not chunk:
            break
        chunks.append(chunk)
        size -= len(chunk)
        offset += len(chunk)
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)


def read_header(fd: int, offset: int, file_size: int) -> RecordHeader:
    """The header at ``offset``; raises :class:`RecordError` if it is short, corrupt or overruns the file."""
    raw = pread_exact(fd, HEADER_SIZE, offset)
    if len(raw) < HEADER_SIZE:
        raise RecordError(
            offset,
            f"truncated record: {len(raw)} of {HEADER_SIZE} header bytes at the end of the file",
            kind="truncated",
        )
    length, length_crc = _HEADER.unpack(raw)
    if masked_crc32c(raw[:8]) != length_crc:
        raise RecordError(
            offset, "length CRC mismatch (corrupt record header)", kind="length_crc", length=length
        )
    header = RecordHeader(offset, length)
    if header.end > file_size:
        available = max(0, file_size - header.data_offset)
        raise RecordError(
            offset,
            f"truncated record: the header says {length} data bytes + {FOOTER_SIZE} CRC bytes, "
            f"only {available} remain in the file",
            kind="truncated",
            length=length,
        )
    return header


def read_data(fd: int, header: RecordHeader) -> bytes:
    """The record's data, with its CRC checked."""
    raw = pread_exact(fd, header.length + FOOTER_SIZE, header.data_offset)
    if len(raw) < header.length + FOOTER_SIZE:
        raise RecordError(
            header.offset, "truncated record: the file ended inside the record's data", kind="truncated"
        )
    data = raw[: header.length]
    (expected,) = _FOOTER.unpack_from(raw, header.length)
    if masked_crc32c(data) != expected:
        raise RecordError(
            header.offset, "data CRC mismatch (corrupt record data)", kind="data_crc", length=header.length
        )
    return data


def read_record(fd: int, offset: int, file_size: int) -> tuple[RecordHeader, bytes]:
    """Header and CRC-checked data of the record at ``offset``."""
    header = read_header(fd, offset, file_size)
    return header, read_data(fd, header)


def _data_crc_holds(fd: int, header: RecordHeader) -> bool:
    try:
        read_data(fd, header)
    except RecordError:
        return False
    return True


def next_valid_header(fd: int, start: int, file_size: int) -> RecordHeader | None:
    """The first record at or after ``start`` whose length CRC and data CRC both hold.

    Candidates are narrowed with numpy: a header's length is below 4 GiB, so its bytes 4..7 are zero;
    only those positions pay for a CRC.
    """
    pos = start
    while pos + HEADER_SIZE <= file_size:
        chunk = pread_exact(fd, _SEARCH_CHUNK + HEADER_SIZE - 1, pos)
        if len(chunk) < HEADER_SIZE:
            return None
        arr = np.frombuffer(chunk, dtype=np.uint8)
        n = len(arr) - HEADER_SIZE + 1
        zero_high = (
            (arr[4 : 4 + n] == 0) & (arr[5 : 5 + n] == 0) & (arr[6 : 6 + n] == 0) & (arr[7 : 7 + n] == 0)
        )
        for i in np.flatnonzero(zero_high).tolist():
            length, length_crc = _HEADER.unpack_from(chunk, i)
            if length >= _MAX_RECORD or masked_crc32c(chunk[i : i + 8]) != length_crc:
                continue
            header = RecordHeader(pos + i, length)
            if header.end <= file_size and _data_crc_holds(fd, header):
                return header
        pos += n
    return None


def resync_offset(fd: int, error: RecordError, file_size: int) -> int | None:
    """Where scanning continues after a header whose length CRC failed at ``error.offset``.

    If only the CRC bytes were damaged, the claimed length still leads to data whose CRC holds:
    continue right after that record. Otherwise search forward for the next valid record. ``None``
    means no valid record follows.
    """
    if error.length is not None:
        claimed = RecordHeader(error.offset, error.length)
        if claimed.length < _MAX_RECORD and claimed.end <= file_size and _data_crc_holds(fd, claimed):
            return claimed.end
    found = next_valid_header(fd, error.offset + 1, file_size)
    return None if found is None else found.offset
