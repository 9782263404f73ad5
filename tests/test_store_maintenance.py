"""Store compaction (content unchanged, crash-safe), check, and format migrations."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest
from test_store import caption
from typer.testing import CliRunner

from poutine_label.cli.main import app
from poutine_label.errors import StoreError
from poutine_label.store import CaptionStore, compaction, layout, migrations
from poutine_label.store import maintenance as maint


def small_parts_store(tmp_path, n=25):
    store = CaptionStore.create(tmp_path / "s")
    for run in ("r1", "r2"):
        w = store.writer(run, flush_rows=3)
        for i in range(n):
            w.add("captions", caption(f"b2:{run}-{i}", f"demo/train/{run}/{i}", run_id=run))
        w.close()
    return store


def content(store):
    con = store.connect()
    return sorted(con.execute("SELECT caption_id, frame_key, explanation, past FROM captions").fetchall())


def test_compact_merges_parts_without_changing_content(tmp_path):
    store = small_parts_store(tmp_path)
    before, parts_before = content(store), len(store.parts("captions"))
    assert parts_before == 18
    report = maint.compact(store.root, target_rows=20)
    assert report.tables["captions"] == {"parts_before": 18, "parts_after": 3, "rows": 50}
    assert len(store.parts("captions")) == 3
    assert content(CaptionStore.open(store.root)) == before
    assert maint.check(store.root)["ok"]
    assert not list(store.root.rglob("*.tmp")) and not list(store.root.glob("compaction-*.json"))


class Crash(Exception):
    pass


def crash_at(monkeypatch, step: str) -> None:
    def crash(name):
        if name == step:
            raise Crash(name)

    monkeypatch.setattr(compaction, "_step", crash)


def test_a_new_part_that_fails_verification_is_rolled_back_into_the_quarantine(tmp_path, monkeypatch):
    store = small_parts_store(tmp_path)
    before = content(store)
    crash_at(monkeypatch, "journal_written")
    with pytest.raises(Crash):
        maint.compact(store.root, target_rows=20)
    monkeypatch.undo()
    (journal_path,) = store.root.glob("compaction-*.json")
    journal = json.loads(journal_path.read_text())
    assert journal["phase"] == "prepared" and journal["rows"] == 50
    assert len(journal["new"]) == 3 and sum(n["rows"] for n in journal["new"]) == 50
    assert all(n["ids_hash"].startswith("sum-b2:") for n in journal["new"])
    damaged = store.root / (journal["new"][1]["path"] + ".tmp")
    table = pq.read_table(damaged)
    pq.write_table(table.slice(1), damaged)  # a readable part that lost a row
    assert content(CaptionStore.open(store.root)) == before  # prepared: the old parts are the truth
    repaired = maint.repair(store.root)
    assert repaired["journals_rolled_back"] == 1 and repaired["journals_finished"] == 0
    assert len(repaired["quarantined_temporaries"]) == 3  # the new parts, kept, not deleted
    assert content(CaptionStore.open(store.root)) == before
    assert len(store.parts("captions")) == 18 and maint.check(store.root)["ok"]


def test_a_committed_compaction_whose_new_part_is_gone_keeps_the_old_parts(tmp_path, monkeypatch):
    store = small_parts_store(tmp_path)
    crash_at(monkeypatch, "committed")
    with pytest.raises(Crash):
        maint.compact(store.root, target_rows=20)
    monkeypatch.undo()
    journal = json.loads(next(store.root.glob("compaction-*.json")).read_text())
    (store.root / journal["new"][0]["path"]).unlink()  # lost from outside
    repaired = maint.repair(store.root)
    assert "is missing" in repaired["journals_unresolved"][0]
    assert all((store.root / rel).is_file() for rel in journal["old"])  # nothing deleted on a guess
    report = maint.check(store.root)
    assert not report["ok"] and report["journal_phases"][0]["phase"] == "committed"
    with pytest.raises(StoreError, match="cannot be finished"):
        maint.compact(store.root)


def test_a_journal_of_an_older_version_is_finished_once_its_old_parts_went(tmp_path):
    store = small_parts_store(tmp_path)
    before = content(store)
    old = store.parts("captions")
    folder = store.root / "captions" / "compact-old"
    folder.mkdir()
    pq.write_table(pq.ParquetDataset([str(p) for p in old]).read(), folder / "part-000000.parquet")
    journal = {"id": "old", "table": "captions", "new": ["captions/compact-old/part-000000.parquet"]}
    journal["old"] = [str(p.relative_to(store.root)) for p in old]
    (store.root / "compaction-old.json").write_text(json.dumps(journal))
    assert content(CaptionStore.open(store.root)) == before  # every old part there: they are the truth
    old[0].unlink()  # the old version died while deleting
    assert content(CaptionStore.open(store.root)) == before  # now the new part is
    assert maint.repair(store.root)["journals_finished"] == 1
    assert content(CaptionStore.open(store.root)) == before and store.parts("captions") == [
        folder / "part-000000.parquet"
    ]


def test_a_damaged_journal_stops_readers_and_repair_leaves_it_for_a_look_by_hand(tmp_path):
    store = small_parts_store(tmp_path)
    (store.root / "compaction-x.json").write_text('{"id": "x", "table": "captions", "new": [')
    with pytest.raises(StoreError, match=r"compaction-x\.json: unreadable compaction journal"):
        CaptionStore.open(store.root).connect()
    assert "unreadable compaction journal" in maint.repair(store.root)["journals_unresolved"][0]
    report = maint.check(store.root)
    assert not report["ok"] and report["journal_phases"][0]["phase"] is None
    assert len(store.parts("captions")) == 18  # nothing moved on a guess


def test_store_cli_compact_and_check(tmp_path, monkeypatch):
    monkeypatch.setenv("NO_COLOR", "1")
    store = small_parts_store(tmp_path)
    runner = CliRunner()
    out = runner.invoke(app, ["store", "compact", "--store", str(store.root)])
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout)["tables"]["captions"]["parts_after"] == 1
    part = store.parts("captions")[0]
    part.write_bytes(part.read_bytes()[:100])  # corrupt it
    bad = runner.invoke(app, ["store", "check", "--store", str(store.root)])
    assert bad.exit_code == 3 and json.loads(bad.stdout)["unreadable"][0]["part"].startswith("captions/")


def test_an_old_store_is_migrated_on_open(tmp_path, monkeypatch):
    store = CaptionStore.create(tmp_path / "s")
    applied = []
    monkeypatch.setattr(layout, "FORMAT_VERSION", 2)
    monkeypatch.setattr(migrations, "FORMAT_VERSION", 2)
    monkeypatch.setattr("poutine_label.store.FORMAT_VERSION", 2)
    monkeypatch.setitem(migrations.MIGRATIONS, 1, ("add-nothing", lambda s: applied.append(s.root)))
    opened = CaptionStore.open(store.root)
    meta = json.loads((store.root / layout.FORMAT_FILE).read_text())
    assert applied == [store.root] and meta["format_version"] == 2 == opened.meta["format_version"]
    assert meta["migrations"][0]["name"] == "add-nothing"
    CaptionStore.open(store.root)
    assert len(applied) == 1  # recorded, not applied twice


def test_an_old_store_without_a_migration_says_how_to(tmp_path, monkeypatch):
    store = CaptionStore.create(tmp_path / "s")
    monkeypatch.setattr(migrations, "FORMAT_VERSION", 2)
    monkeypatch.setattr("poutine_label.store.FORMAT_VERSION", 2)
    with pytest.raises(StoreError, match="no migration from store format 1") as info:
        CaptionStore.open(store.root)
    assert "poutine-label that wrote it" in info.value.hint
    assert pq  # pyarrow stays importable for the store API
