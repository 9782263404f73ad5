"""The captions a review session shows: a seeded draw, stratified by dataset, category and flags.

The population is the store's current captions (``current_captions``: one per frame and
configuration after re-labels), or only those an audit rule flagged (``--flags RULE``). Each
caption's stratum is (dataset, category, flagged or not). Within a stratum the captions are ranked
by a hash of (seed, caption id) (:func:`poutine_label.export.selection.unit_hash`: the same seed
always gives the same order, whatever else the store holds), and caption ``r`` of a stratum of
``m`` gets the position ``(r + u) / m`` (``u``: the stratum's own hashed offset). The draw is the
``N`` captions of lowest position: a systematic stratified sample, each stratum represented in
proportion to its size (within one caption), so accuracies estimated from it need no weights. Two
reviewers given the same seed and size see the same captions in the same order.
"""

from __future__ import annotations

from dataclasses import dataclass

from poutine_label.audit.rules import RULES
from poutine_label.errors import ConfigError
from poutine_label.export.selection import unit_hash
from poutine_label.store import CaptionStore


@dataclass(frozen=True)
class Drawn:
    """One caption to review and the stratum it was drawn from."""

    caption_id: str
    stratum: str


def stratum_name(dataset: str, category: str | None, flagged: bool) -> str:
    return f"{dataset}/{category or 'uncategorised'}/{'flagged' if flagged else 'unflagged'}"


def draw_captions(
    store: CaptionStore, n: int | None = None, *, seed: int = 0, rule: str | None = None
) -> list[Drawn]:
    """``n`` captions (all when None) in review order; see the module docstring."""
    if rule is not None and rule not in RULES:
        raise ConfigError(f"unknown rule {rule!r}", hint=f"one of {', '.join(RULES)}")
    if n is not None and n < 1:
        raise ConfigError(f"--sample must be at least 1, got {n}")
    con = store.connect()
    sql = (
        "SELECT caption_id, dataset, category, caption_id IN (SELECT caption_id FROM flags) "
        "FROM current_captions"
    )
    params: list[str] = []
    if rule is not None:
        sql += " WHERE caption_id IN (SELECT caption_id FROM flags WHERE rule = ?)"
        params.append(rule)
    strata: dict[str, list[str]] = {}
    for caption_id, dataset, category, flagged in con.execute(sql, params).fetchall():
        strata.setdefault(stratum_name(dataset, category, bool(flagged)), []).append(caption_id)
    positioned = []
    for name, ids in strata.items():
        ids.sort(key=lambda cid: (unit_hash(seed, "review", cid), cid))
        offset = unit_hash(seed, "review-stratum", name)
        positioned += [((rank + offset) / len(ids), cid, name) for rank, cid in enumerate(ids)]
    positioned.sort()
    chosen = positioned if n is None else positioned[:n]
    return [Drawn(cid, name) for _, cid, name in chosen]
