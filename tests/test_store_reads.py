"""A reader's DuckDB connection in flat memory: capped, spilling to a folder of its own."""

from __future__ import annotations

from pathlib import Path

import duckdb

from poutine_label.store import READ_MEMORY_LIMIT, CaptionStore, cap_memory


def test_cap_memory_limits_the_connection_and_spills_outside_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    store = CaptionStore.create(tmp_path / "store")
    con = cap_memory(store.connect())
    limit = con.execute("SELECT current_setting('memory_limit')").fetchone()[0]  # "488.2 MiB" for 512MB
    plain = duckdb.connect()
    default = plain.execute("SELECT current_setting('memory_limit')").fetchone()[0]
    plain.execute(f"SET memory_limit = '{READ_MEMORY_LIMIT}'")
    assert limit == plain.execute("SELECT current_setting('memory_limit')").fetchone()[0] != default
    spill = Path(con.execute("SELECT current_setting('temp_directory')").fetchone()[0])
    assert spill.is_dir() and tmp_path not in spill.parents and spill.name.startswith("poutine-label-duckdb-")
    tight = cap_memory(store.connect(), "64MB")  # a sort bigger than the cap still completes (spilled)
    n = tight.execute(
        "SELECT count(*) FROM (SELECT md5(i::VARCHAR) AS h FROM range(2000000) t(i) ORDER BY h)"
    )
    assert n.fetchone()[0] == 2_000_000
    assert not any(tmp_path.glob(".tmp*"))
