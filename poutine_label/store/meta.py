"""The format file ``poutine-store.json``: read strictly, written atomically, rebuilt when broken.

It holds the format name and version (``migrations.py`` upgrades older ones on open) and the
store's id, a random hex string that every part written since is stamped with
(``layout.STORE_ID_KEY``): parts copied in from another store are told by it. A store made before
ids existed gets one the first time it is opened by a process that may write it, under a short
lock (two processes doing it at once agree on one id).

A format file that is not JSON, not an object, or whose fields have the wrong types is a
:class:`FormatFileError`; ``store init --adopt`` or ``store check --repair`` rebuild it
(:func:`rebuild_meta`): the broken file is quarantined, the store id is kept when it can still be
read from the broken text, else taken from the stamps of the parts, and the format version is the
one of the layout the store's folders have (one layout so far: the current version).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import re
import uuid
from collections import Counter
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from poutine_label import __version__
from poutine_label.errors import StoreError
from poutine_label.store.diskio import NO_FLOCK_ERRNOS, Quarantine, write_atomic
from poutine_label.store.integrity import part_problem, part_stamp
from poutine_label.store.layout import (
    FORMAT_FILE,
    FORMAT_NAME,
    FORMAT_VERSION,
    LOCKS,
    TABLES,
    linked_entry,
    part_files,
    unrelated_entries,
)

_STORE_ID = re.compile(r'"store_id"\s*:\s*"([0-9a-f]{32})"')


class FormatFileError(StoreError):
    """``poutine-store.json`` is unreadable or malformed (``store init --adopt`` rebuilds it)."""


class FormatFile(BaseModel):
    model_config = ConfigDict(strict=True, extra="allow")

    format: str
    format_version: int
    store_id: str | None = None
    created_at: str | None = None


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _broken(root: Path, reason: str) -> FormatFileError:
    return FormatFileError(
        f"{root / FORMAT_FILE}: unreadable store metadata ({reason})",
        hint=f"run `poutine-label store init --adopt --store {root}` to rebuild it (the broken file is "
        "quarantined, the parts are kept)",
    )


def read_meta(root: Path) -> dict[str, Any]:
    """The format file's content, validated; a :class:`FormatFileError` when it is broken."""
    path = root / FORMAT_FILE
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise _broken(root, exc.strerror or str(exc)) from exc
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise _broken(root, f"not JSON: {' '.join(str(exc).split())[:120]}") from exc
    if not isinstance(meta, dict):
        raise _broken(root, f"not a JSON object ({type(meta).__name__})")
    try:
        FormatFile.model_validate(meta)
    except ValidationError as exc:
        first = exc.errors(include_url=False, include_input=False)[0]
        where = ".".join(str(p) for p in first["loc"])
        raise _broken(root, f"{where}: {first['msg']}") from exc
    return meta


def new_meta(store_id: str | None = None) -> dict[str, Any]:
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "store_id": store_id or uuid.uuid4().hex,
        "created_by": f"poutine-label {__version__}",
        "created_at": _now(),
    }


def write_meta(root: Path, meta: dict[str, Any]) -> None:
    write_atomic(
        root,
        root / FORMAT_FILE,
        (json.dumps(meta, indent=2) + "\n").encode("utf-8"),
        kept=f"{FORMAT_FILE} is unchanged",
    )


GATE = "meta.gate"


@contextlib.contextmanager
def meta_gate(root: Path) -> Iterator[None]:
    """The short exclusive lock under which the format file is created or given its id
    (``locks/meta.gate``): two processes creating one store at once make one store, one id."""
    key = str(Path(root).resolve())
    if key in _held_gates:  # re-entered by this process (open() inside create()): held already
        yield
        return
    (root / LOCKS).mkdir(parents=True, exist_ok=True)
    with open(root / LOCKS / GATE, "a+b") as gate:
        try:
            fcntl.flock(gate.fileno(), fcntl.LOCK_EX)
        except OSError as exc:  # no flock on this file system: unguarded (the run's locks warn)
            if exc.errno not in NO_FLOCK_ERRNOS:
                raise
        _held_gates.add(key)
        try:
            yield
        finally:
            _held_gates.discard(key)


_held_gates: set[str] = set()


def only_the_gate(entry: Path) -> bool:
    """``entry`` (of a store's folder) is the locks folder holding nothing but the gate."""
    return entry.name == LOCKS and entry.is_dir() and {p.name for p in entry.iterdir()} <= {GATE}


def ensure_store_id(root: Path, meta: dict[str, Any]) -> str | None:
    """The store's id, given to a store that has none (None when it may not be written here)."""
    if isinstance(meta.get("store_id"), str):
        return str(meta["store_id"])
    try:
        with meta_gate(root):
            current = read_meta(root)  # another process may have given it one meanwhile
            if not isinstance(current.get("store_id"), str):
                current["store_id"] = uuid.uuid4().hex
                write_meta(root, current)
    except OSError:  # a store this user may read but not write, or no flock: stays without an id
        return None
    meta["store_id"] = current["store_id"]
    return str(current["store_id"])


def stamped_store_id(root: Path) -> str | None:
    """The store id most of the store's good parts are stamped with (None: no stamped part)."""
    stamps: Counter[str] = Counter()
    for table in TABLES:
        for path in part_files(root, table):
            if linked_entry(root, path) is not None or part_problem(path, table) is not None:
                continue
            with contextlib.suppress(OSError):
                stamp = part_stamp(path)
                if stamp is not None:
                    stamps[stamp] += 1
    return stamps.most_common(1)[0][0] if stamps else None


def layout_version(root: Path) -> int:
    """The format version whose layout the store's folders have (refused when they have none)."""
    unrelated = unrelated_entries(root)
    if unrelated:
        raise StoreError(
            f"{root} holds {unrelated[0]}, which is no file of a caption store: not adopted",
            hint="choose an empty or new folder for a new store",
        )
    return FORMAT_VERSION  # one layout so far


def rebuild_meta(root: Path, stamp: str) -> tuple[dict[str, Any], str | None]:
    """Write a new format file for the store at ``root``; the broken one (if any) goes to the
    quarantine ``stamp``. Returns the new content and the quarantined path (relative)."""
    path = root / FORMAT_FILE
    version = layout_version(root)
    old_text = ""
    if path.is_file():
        with contextlib.suppress(OSError):
            old_text = path.read_bytes().decode("utf-8", "replace")
    found = _STORE_ID.search(old_text)
    store_id = found.group(1) if found else stamped_store_id(root)
    meta = new_meta(store_id)
    meta["format_version"] = version
    meta["rebuilt_at"] = meta.pop("created_at")
    moved = None
    if path.is_file() or path.is_symlink():
        moved = Quarantine(root, stamp).move(path)
    write_meta(root, meta)
    return meta, moved
