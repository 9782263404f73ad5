"""The SQL of the store's views: one row per id out of parts that may repeat it, cheaply.

Each view keeps one row (or the rows of one audit) per id: the first caption of a caption id,
the latest status of a frame, the latest audit of a caption, the current caption of a frame.
The plain way to say that is a window over every row (``QUALIFY row_number() OVER (PARTITION BY
id ...) = 1``), which sorts the whole table, every column of it, for every query, even when no id
repeats, which is nearly always the case. Here the window runs over the *candidates* only:

1. ``_cand``: the hashes of the partitions that may hold more than one row (``GROUP BY
   hash(id) HAVING count(*) > 1``, over the id column alone);
2. the view: every row whose partition is not a candidate, and (``UNION ALL``) the candidate rows
   the window keeps.

This is exact, not a heuristic: a hash collision only sends a partition of one row down the
window path, where it is kept as before, and any partition of two rows or more is a candidate.
The ties of the window are broken by the part file and row number (``filename``,
``file_row_number``: the ``read_parquet`` columns that make a row unique; the old window broke them
arbitrarily), so a view gives the same rows on every query. Tests compare each view with its
plain window definition on stores with repeated ids, re-labels and audits
(``tests/test_store_views.py``).
"""

from __future__ import annotations

ROW_NAME = ("filename", "file_row_number")  # read_parquet's names of a row; never shown in a view


def parquet_source(files_sql: str) -> str:
    """``read_parquet`` over a SQL list of part files of one column layout, with the columns that
    name each row."""
    return f"read_parquet({files_sql}, filename = true, file_row_number = true)"


def repeated(src: str, partition: str) -> str:
    """The hashes of ``partition`` that more than one row of ``src`` shares."""
    return f"SELECT hash({partition}) AS h FROM {src} GROUP BY 1 HAVING count(*) > 1"


def latest(
    src: str,
    partition: str,
    order: str,
    *,
    candidates: str | None = None,
    ties: bool = False,
    keep_row_name: bool = False,
    name: str = "",
    before: tuple[str, ...] = (),
    between: str = "",
) -> str:
    """The rows of ``src`` (a source with :data:`ROW_NAME` columns) the window ``row_number() OVER
    (PARTITION BY partition ORDER BY order) = 1`` keeps (``rank()`` with ``ties``: every row tied
    for first), with the window run over the rows of ``candidates`` (a query of hashes ``h`` of
    ``partition``: at least every partition with two rows or more; :func:`repeated` by default).
    ``name`` tells apart the common table expressions of a view nested in another; ``before`` and
    ``between`` define more of them, before and after the candidates (``order`` may name them)."""
    ctes, body = _latest(src, partition, order, candidates, ties, keep_row_name, name)
    return f"WITH {', '.join([*before, *ctes, *([between.strip().rstrip(',')] if between else [])])} {body}"


def _latest(
    src: str, partition: str, order: str, candidates: str | None, ties: bool, keep_row_name: bool, name: str
) -> tuple[list[str], str]:
    """:func:`latest` as its common table expressions and the query over them."""
    candidates = candidates or repeated(src, partition)
    window = "rank" if ties else "row_number"
    tie_break = "" if ties else ", filename, file_row_number"
    columns = "*" if keep_row_name else "* EXCLUDE (filename, file_row_number)"
    cand = f"_cand{name}"
    body = (
        f"SELECT {columns} FROM {src} WHERE hash({partition}) NOT IN (SELECT h FROM {cand}) UNION ALL "
        f"SELECT {columns} FROM (SELECT * FROM {src} WHERE hash({partition}) IN (SELECT h FROM {cand}) "
        f"QUALIFY {window}() OVER (PARTITION BY {partition} ORDER BY {order}{tie_break}) = 1)"
    )
    return [f"{cand} AS MATERIALIZED ({candidates})"], body


CAPTIONS_PARTITION, CAPTIONS_ORDER = "caption_id", "created_at, run_id"  # the first row of a caption id


def first_captions(captions_src: str) -> str:
    """The ``captions`` view (with :data:`ROW_NAME`): the first row of each caption id."""
    return latest(captions_src, CAPTIONS_PARTITION, CAPTIONS_ORDER, keep_row_name=True)


# an audit's place in the order "audited_at DESC, audit_id DESC" (NULLs last) as one comparable value
AUDIT_KEY = (
    "struct_pack(has_t := audited_at IS NOT NULL, t := coalesce(epoch_us(audited_at), 0), "
    "has_a := audit_id IS NOT NULL, a := coalesce(audit_id, ''))"
)


def latest_audit(src: str, name: str = "") -> str:
    """The rows of each caption's latest audit in ``src`` (a source with :data:`ROW_NAME`): what
    ``rank() OVER (PARTITION BY caption_id ORDER BY audited_at DESC, audit_id DESC) = 1`` keeps.

    The newest audit of each caption is one hash aggregate (``max`` of the audit key), and the
    rows are joined back to it: both spill past DuckDB's memory cap. A window would sort every
    check; the candidate split of :func:`latest` (every caption is a candidate after an
    ``inspect audit --all``) ran its two mark joins beside this join and did not fit in the cap
    at 2.4 M captions."""
    top = f"_top{name}"
    return (
        f"WITH {top} AS (SELECT caption_id, max({AUDIT_KEY}) AS k FROM {src} GROUP BY 1) "
        f"SELECT s.* EXCLUDE (filename, file_row_number) FROM {src} s JOIN {top} "
        f"ON s.caption_id IS NOT DISTINCT FROM {top}.caption_id WHERE {AUDIT_KEY} = {top}.k"
    )


def relabelled(captions_src: str) -> str:
    """Frames with more than one caption: only a re-label names another caption as its first."""
    return (
        f"SELECT DISTINCT hash(base_caption_id) AS h FROM {captions_src} "
        "WHERE base_caption_id IS NOT NULL AND base_caption_id <> caption_id"
    )


CURRENT_PARTITION = "coalesce(base_caption_id, caption_id)"


def current_captions(captions_src: str, checks_src: str) -> str:
    """The current caption of each frame and configuration: of a caption and its re-labels, the
    newest without flags, else the newest, over the first row of each caption id of
    ``captions_src`` (:func:`first_captions`, one query: its candidates are found once). Flags are
    those of each candidate caption's latest audit, read for the candidates only."""
    ctes, body = _latest(captions_src, CAPTIONS_PARTITION, CAPTIONS_ORDER, None, False, True, "_first")
    captions = "_first_captions"
    before = (*ctes, f"{captions} AS NOT MATERIALIZED ({body})")
    mine = f"(SELECT caption_id FROM {captions} WHERE hash({CURRENT_PARTITION}) IN (SELECT h FROM _cand_current))"
    their_checks = f"(SELECT * FROM {checks_src} WHERE caption_id IN {mine})"
    audits = latest_audit(their_checks, name="_current_checks")
    flagged = f"_flagged_current AS MATERIALIZED (SELECT caption_id FROM ({audits}) WHERE status = 'flag')"
    order = (
        "caption_id IN (SELECT caption_id FROM _flagged_current), "
        "coalesce(redo, 0) DESC, created_at DESC, run_id DESC"
    )
    return latest(
        captions,
        CURRENT_PARTITION,
        order,
        candidates=relabelled(captions_src),
        name="_current",
        before=before,
        between=flagged,
    )
