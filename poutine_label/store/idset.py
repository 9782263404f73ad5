"""A compact set of caption ids: what a run (and its writer) knows is done, in flat memory.

A caption id is ``"b2:"`` and the 64 hex digits of a BLAKE2b digest (``poutine_label.ids``): held
as a Python ``set`` of strings, each costs about 150 bytes, 360 MB for 2.4M captions, and a
resume reads every one before its first frame. :class:`IdSet` keeps instead the first 16 bytes
(128 bits) of each digest in one sorted NumPy array, 16 bytes an id, with membership by binary
search (``np.searchsorted``). It is built from Arrow arrays of the ids (record batches of the
store's ``caption_id`` column), never from the whole column as Python strings.

The truncation is a choice, not an accident: two different ids share their first 128 bits with
chance about 2^-128, so a frame is wrongly taken as done with chance about n / 2^128 for a store
of n ids (about 7e-33 for 2.4M ids): far below a disk's undetected error rate. Ids of any other
shape (tests, hand-written rows, a future hash prefix) are kept exactly in a small Python set.
Ids added during a run (:meth:`IdSet.add`, the writer's dedupe) go to a small side set.

An :class:`IdSet` answers ``in``, ``len``, ``==`` and ``&`` against a set of strings, and ``|``
against another :class:`IdSet`; it cannot list its b2 ids (only their first half is kept), so it
has no ``__iter__``: query the store (``SELECT caption_id FROM captions``) for the ids themselves.
It pickles as its arrays (Ray ships it to reader tasks).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Set
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

__all__ = ["DIGEST_BYTES", "IdSet"]

PREFIX = "b2:"
HEX_DIGITS = 64  # a b2 id's digest: 32 bytes as lowercase hex
DIGEST_BYTES = 16  # what is kept of it: its first 128 bits
_ID_LENGTH = len(PREFIX) + HEX_DIGITS
_B2_ID = re.compile(r"b2:[0-9a-f]{64}")
_DTYPE = np.dtype(f"S{DIGEST_BYTES}")
# ASCII byte -> its hex digit's value; 255 for a byte that is not a lowercase hex digit
_HEX_VALUE = np.full(256, 255, dtype=np.uint8)
for _value, _char in enumerate(b"0123456789abcdef"):
    _HEX_VALUE[_char] = _value


def digest_of(caption_id: str) -> bytes | None:
    """The 16 bytes an :class:`IdSet` keeps of a ``b2:`` id; None for an id of any other shape."""
    if len(caption_id) != _ID_LENGTH or not _B2_ID.fullmatch(caption_id):
        return None
    return bytes.fromhex(caption_id[len(PREFIX) : len(PREFIX) + 2 * DIGEST_BYTES])


def _digests(ids: pa.Array) -> tuple[np.ndarray, list[str]]:
    """The digests of an Arrow string array's b2 ids, and its other (non-null) ids as strings."""
    if ids.null_count:
        ids = ids.drop_null()
    if not len(ids):
        return np.empty(0, dtype=_DTYPE), []
    if not (pa.types.is_string(ids.type) or pa.types.is_large_string(ids.type)):
        ids = ids.cast(pa.string())
    shaped = pc.equal(pc.binary_length(ids), _ID_LENGTH)
    shaped = pc.and_(shaped, pc.starts_with(ids, PREFIX))
    odd = ids.filter(pc.invert(shaped))
    if len(odd):
        ids = ids.filter(shaped)
    # every id left is 67 bytes: the values buffer is an (n, 67) block, no per-id Python object
    if not len(ids):
        return np.empty(0, dtype=_DTYPE), odd.to_pylist()
    offset_type = np.dtype(np.int64 if pa.types.is_large_string(ids.type) else np.int32)
    _, offsets_buffer, values = ids.buffers()
    first = np.frombuffer(
        offsets_buffer, dtype=offset_type, count=1, offset=ids.offset * offset_type.itemsize
    )
    block = np.frombuffer(values, dtype=np.uint8, count=len(ids) * _ID_LENGTH, offset=int(first[0]))
    hexes = _HEX_VALUE[block.reshape(len(ids), _ID_LENGTH)[:, len(PREFIX) :]]
    bad = (hexes == 255).any(axis=1)  # "b2:" and 64 bytes, but not all lowercase hex digits
    kept = hexes[:, : 2 * DIGEST_BYTES]
    packed = (kept[:, 0::2] << 4) | kept[:, 1::2]
    digests = np.ascontiguousarray(packed[~bad] if bad.any() else packed).view(_DTYPE).ravel()
    others = odd.to_pylist() + (ids.filter(pa.array(bad)).to_pylist() if bad.any() else [])
    return digests, others


class _Builder:
    """Digests gathered batch by batch into one growing buffer (no list of chunks to concatenate)."""

    def __init__(self, capacity: int) -> None:
        self.buffer = np.empty(max(capacity, 0), dtype=_DTYPE)
        self.size = 0
        self.exact: set[str] = set()

    def extend(self, ids: pa.Array | pa.ChunkedArray) -> None:
        for chunk in ids.chunks if isinstance(ids, pa.ChunkedArray) else [ids]:
            digests, others = _digests(chunk)
            self.exact.update(others)
            end = self.size + len(digests)
            if end > len(self.buffer):
                grown = np.empty(max(end, 2 * len(self.buffer)), dtype=_DTYPE)
                grown[: self.size] = self.buffer[: self.size]
                self.buffer = grown
            self.buffer[self.size : end] = digests
            self.size = end

    def build(self) -> IdSet:
        digests = self.buffer[: self.size] if self.size < len(self.buffer) else self.buffer
        if self.size < len(self.buffer):
            digests = digests.copy()  # give back the buffer's unused tail
        self.buffer = np.empty(0, dtype=_DTYPE)
        digests.sort()  # in place
        if len(digests) > 1:
            repeated = digests[1:] == digests[:-1]  # an id written twice (two shards, say)
            if repeated.any():
                digests = digests[np.concatenate(([True], ~repeated))]
        return IdSet._of(digests, self.exact)


class IdSet:
    """Caption ids in 16 bytes each (see the module's docstring for the 128-bit truncation)."""

    __slots__ = ("_added", "_digests", "_exact")
    __hash__ = None  # type: ignore[assignment]  # mutable (add), like set

    def __init__(self, ids: Iterable[str] = ()) -> None:
        self._digests = np.empty(0, dtype=_DTYPE)
        self._exact: set[str] = set()
        self._added: set[bytes] = set()
        for caption_id in ids:
            self.add(caption_id)

    @classmethod
    def _of(cls, digests: np.ndarray, exact: set[str]) -> IdSet:
        made = cls()
        made._digests, made._exact = digests, exact
        return made

    @classmethod
    def from_arrow(cls, arrays: Iterable[pa.Array | pa.ChunkedArray], *, capacity: int = 0) -> IdSet:
        """The ids of Arrow string arrays (record batches' id column, say), read one at a time;
        ``capacity``: how many ids to expect (a guess; past it the buffer grows)."""
        builder = _Builder(capacity)
        for array in arrays:
            builder.extend(array)
        return builder.build()

    def _has_digest(self, digest: bytes) -> bool:
        if digest in self._added:
            return True
        at = int(np.searchsorted(self._digests, digest))
        # compared as raw bytes: an S16 item read back as a scalar loses its trailing zero bytes
        return at < len(self._digests) and self._digests[at : at + 1].tobytes() == digest

    def __contains__(self, caption_id: object) -> bool:
        if not isinstance(caption_id, str):
            return False
        digest = digest_of(caption_id)
        return caption_id in self._exact if digest is None else self._has_digest(digest)

    def __len__(self) -> int:
        return len(self._digests) + len(self._exact) + len(self._added)

    def add(self, caption_id: str) -> None:
        """Add one id (an id the run writes); kept in a side set beside the sorted array."""
        digest = digest_of(caption_id)
        if digest is None:
            self._exact.add(caption_id)
        elif not self._has_digest(digest):
            self._added.add(digest)

    def _sorted(self) -> np.ndarray:
        """Every digest, the added ones merged in, sorted."""
        if not self._added:
            return self._digests
        added = np.frombuffer(b"".join(sorted(self._added)), dtype=_DTYPE)
        return np.insert(self._digests, np.searchsorted(self._digests, added), added)

    def __or__(self, other: IdSet) -> IdSet:
        if not isinstance(other, IdSet):
            return NotImplemented
        digests = np.union1d(self._sorted(), other._sorted()).astype(_DTYPE, copy=False)
        return IdSet._of(digests, self._exact | other._exact)

    def __and__(self, other: Iterable[str]) -> set[str]:
        """The ids of ``other`` (strings) that are in this set."""
        return {caption_id for caption_id in other if caption_id in self}

    __rand__ = __and__

    def __eq__(self, other: object) -> bool:
        if isinstance(other, IdSet):
            same = self._exact == other._exact and len(self) == len(other)
            return same and bool(np.array_equal(self._sorted(), other._sorted()))
        if isinstance(other, Set):
            return len(self) == len(other) and all(caption_id in self for caption_id in other)
        return NotImplemented

    def __repr__(self) -> str:
        return f"IdSet({len(self)} ids)"

    def __getstate__(self) -> dict[str, Any]:
        return {"digests": self._sorted(), "exact": self._exact}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._digests, self._exact, self._added = state["digests"], state["exact"], set()
