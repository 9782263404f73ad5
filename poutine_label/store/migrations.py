"""Store format migrations, applied when a store of an older format version is opened.

``MIGRATIONS[n]`` upgrades a store from format version ``n`` to ``n + 1``; each is applied and
then recorded in the format file (``migrations`` list) before the next one runs, so an interrupted
upgrade resumes where it stopped. Format version 1 is the first; nothing to migrate yet.

A migration gets the opened store as :class:`MigratingStore` (its folder and format file), not
the ``CaptionStore`` class: the store's package imports this module, never the other way round.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

from poutine_label.errors import StoreError
from poutine_label.store.layout import FORMAT_VERSION
from poutine_label.store.meta import write_meta


class MigratingStore(Protocol):
    """What a migration sees of the store it upgrades (``CaptionStore`` is one)."""

    root: Path
    meta: dict[str, Any]


MIGRATIONS: dict[int, tuple[str, Callable[[MigratingStore], None]]] = {}


def migrate(store: MigratingStore, from_version: int) -> None:
    version = from_version
    while version < FORMAT_VERSION:
        if version not in MIGRATIONS:
            raise StoreError(
                f"{store.root}: no migration from store format {version}",
                hint="re-create the store with this version, or open it with the poutine-label that wrote it",
            )
        name, step = MIGRATIONS[version]
        step(store)
        version += 1
        store.meta["format_version"] = version
        store.meta.setdefault("migrations", []).append(
            {
                "name": name,
                "to_version": version,
                "applied_at": datetime.now(UTC).isoformat(timespec="seconds"),
            }
        )
        write_meta(store.root, store.meta)
