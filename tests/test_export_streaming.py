"""The export reads its captions in batches into a keyed file (``export/captions.py``): the output
is byte for byte the previous in-memory index's, on stores read in many batches."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
from export_fixtures import export, wod_store, wod_store_twice

from poutine_label.export import captions as captions_module
from poutine_label.export.captions import _COLUMNS, CURRENT_VIEW, CaptionIndex, CaptionRows
from poutine_label.export.formats import WRITERS
from poutine_label.store import CaptionStore, fetch_row


def previous_load(store: CaptionStore, *, drop_flagged: bool = False) -> CaptionIndex:
    """``CaptionIndex.load`` before the keyed file: every chosen caption fetched into one dict."""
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
    return CaptionIndex(by_key, f"{view}: {rule}", int(total) - len(by_key))


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def small_batches(monkeypatch):
    monkeypatch.setattr(captions_module, "BATCH_ROWS", 2)  # the test stores span many record batches
    monkeypatch.setattr(captions_module, "_LOOKUP_KEYS", 2)  # and a scenario many lookups


SFT_FORMATS = [name for name, writer in WRITERS.items() if "sft" in writer.tasks]


@pytest.mark.parametrize("fmt", SFT_FORMATS)
@pytest.mark.parametrize("twice", [False, True], ids=["one-run", "two-runs"])
def test_export_output_is_byte_identical_to_the_in_memory_index(
    tmp_path, tmp_path_factory, monkeypatch, small_batches, fmt, twice
):
    store = (wod_store_twice if twice else wod_store)(tmp_path_factory)
    streamed = CaptionIndex.load(CaptionStore.open(store))
    assert isinstance(streamed.by_key, CaptionRows) and len(streamed) >= 3 * captions_module.BATCH_ROWS
    args = ["sft", "--store", str(store), "--format", fmt, "--fraction", "0.5", "--seed", "3"]
    # Both into the same folder, one after the other: the recipe and the summary name the folder.
    out = tmp_path / "out"
    new = export(*args, "--out", str(out))
    new_files = _files(out)
    shutil.rmtree(out)
    with monkeypatch.context() as patch:
        patch.setattr(CaptionIndex, "load", classmethod(lambda cls, s, **kw: previous_load(s, **kw)))
        old = export(*args, "--out", str(out))
    assert new == old and new["cot"] > 0
    assert new_files == _files(out)


def test_the_keyed_rows_are_the_in_memory_rows(tmp_path_factory, small_batches):
    store = CaptionStore.open(wod_store_twice(tmp_path_factory))
    for drop_flagged in (False, True):
        streamed = CaptionIndex.load(store, drop_flagged=drop_flagged)
        before = previous_load(store, drop_flagged=drop_flagged)
        assert (streamed.source, streamed.duplicates, len(streamed)) == (
            before.source,
            before.duplicates,
            len(before),
        )
        expected: dict[str, Any] = dict(before.by_key)
        assert sorted(streamed.by_key) == sorted(expected)
        keys = [*expected, "wod_e2e/training/no-such/0"]
        got = streamed.get_many(keys)
        assert set(got) == set(expected)
        for key, row in expected.items():
            stored = {
                **row,
                "future": [list(p) for p in row["future"]] if row["future"] is not None else None,
            }
            assert got[key] == stored == streamed.get(key)
        assert streamed.get("wod_e2e/training/no-such/0") is None
        datasets, splits = {"wod_e2e"}, ["training"]
        some = [k for k in expected if k.startswith("wod_e2e/training/")][:4]
        assert streamed.count_outside(datasets, splits, len(some)) == before.count_outside(
            datasets, splits, set(some)
        )
