"""Store format migrations, applied when a store of an older format version is opened.

``MIGRATIONS[n]`` upgrades a store from format version ``n`` to ``n + 1``; each is applied and
then recorded in the format file (``migrations`` list) before the next one runs, so an interrupted
upgrade resumes where it stopped. Format version 1 is the first; nothing to migrate yet.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime
from typing import TYPE_CHECKING

from poutine_label.errors import StoreError
from poutine_label.store.layout import FORMAT_VERSION
from poutine_label.store.meta import write_meta

if TYPE_CHECKING:
    from poutine_label.store import CaptionStore

MIGRATIONS: dict[int, tuple[str, Callable[[CaptionStore], None]]] = {}


def migrate(store: CaptionStore, from_version: int) -> None:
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
