"""CoVLA's JSONL files as a stream of JSON objects, keyed by frame id.

The releases encode the same records three ways (``shared/reference/covla.md`` §1.3):

* Full ``states``/``captions``: one ``{"<frame_idx>": {record}}`` object per line;
* Mini ``states``: the record itself per line, with ``frame_id`` and a nested ``ego_state``;
* Mini ``captions``: records concatenated with no newline between them.

:func:`iter_objects` reads all of them with one ``JSONDecoder.raw_decode`` loop, so line breaks do
not matter. A malformed object is reported and the loop resynchronises at the next line start (or
the next ``}{`` boundary in a concatenated file), so one bad line costs one record, not the file.
:func:`read_frame_records` then unwraps the frame-key form, flattens ``ego_state`` and keys every
record by its frame id: never by position, because caption files can have fewer records than the
states file and a dropped line would shift every later frame.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

_DECODER = json.JSONDecoder()
_WS = re.compile(r"[ \t\r\n]*")
_FRAME_KEY_HINT = re.compile(r'^\{\s*"(\d+)"\s*:')
_FRAME_ID_HINT = re.compile(r'"frame_id"\s*:\s*(\d+)')


@dataclass(frozen=True, slots=True)
class BadObject:
    """A stretch of the file that is not a JSON object: where it starts and why it failed."""

    line: int
    reason: str
    frame_hint: int | None  # the frame id the broken text names, when it can be read


def _skip_ws(text: str, pos: int) -> int:
    """The first offset at or after ``pos`` that is not JSON white space."""
    match = _WS.match(text, pos)
    assert match is not None  # ``[...]*`` matches (the empty string) at any position
    return match.end()


def _resync(text: str, start: int) -> int:
    """Where to resume after a broken object that starts at ``start``."""
    newline = text.find("\n", start)
    boundary = text.find("}{", start)
    candidates = [p + 1 for p in (newline, boundary) if p >= 0]
    return min(candidates) if candidates else len(text)


def _frame_hint(fragment: str) -> int | None:
    match = _FRAME_KEY_HINT.match(fragment) or _FRAME_ID_HINT.search(fragment)
    return int(match.group(1)) if match else None


def iter_objects(text: str) -> Iterator[tuple[int, Any] | BadObject]:
    """``(line, object)`` for each JSON value in ``text``, or a :class:`BadObject` for broken text."""
    end = len(text)
    line, counted = 1, 0  # line number at offset ``counted``, advanced incrementally (not rescanned)

    def line_at(pos: int) -> int:
        nonlocal line, counted
        line += text.count("\n", counted, pos)
        counted = pos
        return line

    pos = _skip_ws(text, 0)
    while pos < end:
        try:
            obj, stop = _DECODER.raw_decode(text, pos)
        except json.JSONDecodeError as exc:
            resume = _resync(text, pos)
            yield BadObject(line_at(pos), f"malformed JSON ({exc.msg})", _frame_hint(text[pos:resume]))
            pos = _skip_ws(text, resume)
            continue
        yield line_at(pos), obj
        pos = _skip_ws(text, stop)


def unwrap(obj: Any) -> tuple[int | None, Any]:
    """``({"12": rec})`` -> ``(12, rec)``; a record with ``frame_id`` -> ``(frame_id, rec)``; else ``(None, obj)``."""
    if isinstance(obj, dict) and len(obj) == 1:
        ((key, value),) = obj.items()
        if isinstance(key, str) and key.isdigit():
            return int(key), value
    if (
        isinstance(obj, dict)
        and isinstance(obj.get("frame_id"), int)
        and not isinstance(obj["frame_id"], bool)
    ):
        return obj["frame_id"], obj
    return None, obj


def flatten(record: dict[str, Any]) -> dict[str, Any]:
    """Lift a Mini record's ``ego_state`` fields to the top level, where the Full release has them."""
    ego = record.get("ego_state")
    if not isinstance(ego, dict):
        return record
    flat = {k: v for k, v in record.items() if k != "ego_state"}
    for key, value in ego.items():
        flat.setdefault(key, value)
    return flat


@dataclass
class FrameRecords:
    """One file's records by frame id, plus what could not be used (line, frame hint, reason)."""

    path: Path
    records: dict[int, dict[str, Any]] = field(default_factory=dict)
    problems: list[tuple[str, str]] = field(default_factory=list)  # (record, reason)
    broken_frames: set[int] = field(default_factory=set)  # frame ids named by broken records
    objects: int = 0  # JSON objects seen, broken ones included: the file's record count


def read_frame_records(path: Path) -> FrameRecords:
    """Parse ``path`` (any of the three encodings) into records keyed by frame id.

    Raises ``OSError`` (missing or unreadable file) and ``UnicodeDecodeError``; everything inside the
    file that is wrong is collected in ``problems`` instead.
    """
    out = FrameRecords(Path(path))
    text = Path(path).read_text(encoding="utf-8")
    for item in iter_objects(text):
        out.objects += 1
        if isinstance(item, BadObject):
            where = (
                f"frame {item.frame_hint} (line {item.line})"
                if item.frame_hint is not None
                else f"line {item.line}"
            )
            out.problems.append((where, item.reason))
            if item.frame_hint is not None:
                out.broken_frames.add(item.frame_hint)
            continue
        line, obj = item
        frame_id, record = unwrap(obj)
        if frame_id is None:
            out.problems.append(
                (f"line {line}", 'record has no frame id (neither a {"<frame>": ...} key nor frame_id)')
            )
            continue
        if not isinstance(record, dict):
            # traffic_lights/front_car may hold null or a list for a frame; states and captions may not
            out.problems.append(
                (f"frame {frame_id} (line {line})", f"record is {type(record).__name__}, not an object")
            )
            out.broken_frames.add(frame_id)
            continue
        if frame_id in out.records:
            out.problems.append(
                (f"frame {frame_id} (line {line})", "duplicate frame id: the first record is kept")
            )
            continue
        out.records[frame_id] = flatten(record)
    return out
