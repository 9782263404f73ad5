"""The export reads its captions in batches into a keyed file (``export/captions.py``) and GRPO keeps
its samples on disk until the held-out draw (``export/spool.py``): the output is byte for byte the
previous in-memory export's, on stores read in many batches and spools read in many pages."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
from export_fixtures import export, wod_dataset, wod_store, wod_store_twice

from poutine_label.export import captions as captions_module
from poutine_label.export import exporter as exporter_module
from poutine_label.export import spool as spool_module
from poutine_label.export.captions import _COLUMNS, CURRENT_VIEW, CaptionIndex, CaptionRows
from poutine_label.export.formats import WRITERS
from poutine_label.export.samples import Sample
from poutine_label.export.selection import held_out_scenarios, unit_hash
from poutine_label.export.spool import SampleSpool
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


class InMemorySpool:
    """The GRPO export before the spool: every sample in a dict of lists by scenario."""

    def __init__(self) -> None:
        self.by_scenario: dict[str, list[Any]] = {}

    @property
    def scenario_count(self) -> int:
        return len(self.by_scenario)

    def add(self, scenario: str, sample: Any) -> None:
        self.by_scenario.setdefault(scenario, []).append(sample)

    def scenarios(self) -> list[str]:
        return list(self.by_scenario)

    def samples(self, scenarios: Any, *, inside: bool) -> list[Any]:
        return [s for k, v in self.by_scenario.items() if (k in scenarios) == inside for s in v]

    def close(self) -> None:
        pass


GRPO_FORMATS = [name for name, writer in WRITERS.items() if "grpo" in writer.tasks]


@pytest.mark.parametrize("fmt", GRPO_FORMATS)
@pytest.mark.parametrize("held_out", [0, 2])
def test_grpo_output_is_byte_identical_to_the_in_memory_export(
    tmp_path, tmp_path_factory, monkeypatch, fmt, held_out
):
    monkeypatch.setattr(spool_module, "_READ_ROWS", 1)  # every sample its own page
    root = str(wod_dataset(tmp_path_factory).root)
    args = ["grpo", "-d", "wod-e2e", "--root", root, "-f", fmt, "--held-out", str(held_out), "--seed", "1"]
    out = tmp_path / "out"
    new = export(*args, "--out", str(out))
    new_files = _files(out)
    shutil.rmtree(out)
    with monkeypatch.context() as patch:
        patch.setattr(exporter_module, "SampleSpool", InMemorySpool)
        old = export(*args, "--out", str(out))
    assert new == old and sum(new["samples"].values()) >= 5
    assert ("heldout" in new["samples"]) == bool(held_out)
    assert new_files == _files(out)


def _sample(scenario: str, i: int) -> Sample:
    return Sample(f"d/s/{scenario}/{i}", "grpo", [], [], "d", "s", scenario, i, category=f"c{i % 3}")


def test_the_spool_gives_back_the_in_memory_order_of_interleaved_scenarios(monkeypatch):
    monkeypatch.setattr(spool_module, "_READ_ROWS", 3)
    # a frames-jsonl file may interleave scenarios: a scenario that comes back joins its first group
    order = ["a", "a", "b", "a", "c", "c", "b", "d", "a", "e"]
    spool, memory = SampleSpool(), InMemorySpool()
    try:
        for i, scenario in enumerate(order):
            for kept in (spool, memory):
                kept.add(scenario, _sample(scenario, i))
        assert spool.scenario_count == memory.scenario_count == 5
        assert list(spool.scenarios()) == memory.scenarios() == ["a", "b", "c", "d", "e"]
        for held in (set(), {"b"}, {"a", "e"}, {"a", "b", "c", "d", "e"}, {"no-such"}):
            for inside in (False, True):
                assert list(spool.samples(held, inside=inside)) == memory.samples(held, inside=inside)
    finally:
        spool.close()


def test_held_out_scenarios_of_a_stream_are_those_of_the_list():
    names = [f"training/scenario-{i:03d}" for i in range(200)]
    for count in (0, 1, 7, 199, 200, 250):
        assert held_out_scenarios(iter(names), count, 5) == held_out_scenarios(names, count, 5)
        assert held_out_scenarios(iter(names), count, 5) == set(
            sorted(names, key=lambda s: unit_hash(5, "held-out", s))[:count]
        )
