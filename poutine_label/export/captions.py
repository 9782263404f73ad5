"""The captions an export uses: one per frame, looked up by frame key.

A store can hold several captions of one frame (a new prompt, model or sampling setting gives new
caption ids beside the old ones). When the store defines a ``current_captions`` view (the current
caption of each frame and configuration after the audit: of a caption and its re-labels, the
newest without flags), it is the source; otherwise the ``captions`` view is. Either way one
caption per frame key is kept, deterministically: one without audit flags first (when the store
has a ``flags`` view), then the newest (``created_at``), then the largest caption id on a tie.
``drop_flagged`` leaves flagged captions out altogether (their frames can still be trajectory-only
samples).

Only the columns the chain of thought needs are loaded (the answer, and the future the caption was
made for, to catch a caption whose frame changed since), so 240 k captions stay small in memory.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from poutine_label.schemas import CRITICAL_OBJECT_CLASSES
from poutine_label.store import CaptionStore, fetch_row

CURRENT_VIEW = "current_captions"
_COLUMNS = [
    "frame_key",
    "caption_id",
    *[f"critical_{name}" for name in CRITICAL_OBJECT_CLASSES],
    "explanation",
    "speed",
    "command",
    "future",
]
FUTURE_TOLERANCE_M = 1e-3


@dataclass
class CaptionIndex:
    """Frame key -> the caption row (a dict of ``_COLUMNS``) an export uses."""

    by_key: dict[str, dict[str, Any]] = field(default_factory=dict)
    source: str = "none"
    duplicates: int = 0  # captions of the source view not used (another caption of the frame won, or flagged)

    @classmethod
    def empty(cls) -> CaptionIndex:
        return cls()

    @classmethod
    def load(cls, store: CaptionStore, *, drop_flagged: bool = False) -> CaptionIndex:
        con = store.connect()
        views = {r[0] for r in con.execute("SELECT view_name FROM duckdb_views()").fetchall()}
        view = CURRENT_VIEW if CURRENT_VIEW in views else "captions"
        flagged = "caption_id IN (SELECT caption_id FROM flags)" if "flags" in views else "false"
        where = f"WHERE NOT ({flagged})" if drop_flagged else ""
        cols = ", ".join(f'"{c}"' for c in _COLUMNS)
        total = fetch_row(con, f"SELECT count(*) FROM {view}")[0]
        rows = con.execute(
            f"SELECT {cols} FROM {view} {where} QUALIFY row_number() OVER "
            f"(PARTITION BY frame_key ORDER BY {flagged}, created_at DESC, caption_id DESC) = 1"
        ).fetchall()
        by_key = {r[0]: dict(zip(_COLUMNS, r, strict=True)) for r in rows}
        rule = "unflagged first, then newest (created_at, caption_id) per frame"
        if drop_flagged:
            rule += "; flagged captions dropped"
        return cls(by_key, f"{view}: {rule}", int(total) - len(by_key))

    def count_outside(self, datasets: set[str], splits: list[str], matched: set[str]) -> int:
        """Captions of these datasets and splits whose frame key is not in ``matched`` (the pool)."""
        prefixes = tuple(f"{d}/{s}/" for d in datasets for s in splits)
        if not prefixes:
            return 0
        return sum(1 for k in self.by_key if k.startswith(prefixes) and k not in matched)

    def __contains__(self, key: object) -> bool:
        return key in self.by_key

    def __len__(self) -> int:
        return len(self.by_key)

    def get(self, key: str) -> Mapping[str, Any] | None:
        return self.by_key.get(key)


def matches_future(caption: Mapping[str, Any], future: np.ndarray | None) -> bool:
    """Whether a caption was made for this future (a caption explains *this* trajectory)."""
    stored = caption.get("future")
    if stored is None or future is None:
        return False
    arr = np.asarray(stored, dtype=np.float64)
    return arr.shape == future.shape and bool(np.max(np.abs(arr - future)) <= FUTURE_TOLERANCE_M)
