"""Samples kept on disk until an export knows where each goes (GRPO's held-out split).

The held-out scenarios are drawn among every scenario with a rated frame, so none is known before
the walk ends. Instead of holding the samples in memory until then, the walk appends each one to a
SQLite file in a temporary folder, keyed by (the scenario's order of first appearance, the sample's
order within it); the export then reads them back in that order, one split at a time. That is the
order in which samples grouped in memory by scenario were written, so the files are the same, and
memory holds one sample at a time at any export size.
"""

from __future__ import annotations

import pickle
import sqlite3
import tempfile
from collections.abc import Collection, Iterator
from pathlib import Path

from poutine_label.export.samples import Sample

_READ_ROWS = 256  # samples fetched from the file per query while reading back


class SampleSpool:
    """Samples by scenario, on disk (see the module docstring); ``close`` removes the file."""

    def __init__(self) -> None:
        self._folder = tempfile.TemporaryDirectory(prefix="poutine-export-spool-")
        self._db = sqlite3.connect(Path(self._folder.name) / "spool.sqlite")
        self._db.execute("PRAGMA journal_mode = OFF")
        self._db.execute("PRAGMA synchronous = OFF")
        self._db.execute(
            "CREATE TABLE scenarios (name TEXT PRIMARY KEY, rank INTEGER NOT NULL) WITHOUT ROWID"
        )
        self._db.execute(
            "CREATE TABLE samples (rank INTEGER, seq INTEGER, body BLOB NOT NULL, PRIMARY KEY (rank, seq))"
            " WITHOUT ROWID"
        )
        self._last: tuple[str, int, int] | None = None  # the scenario appended to last: name, rank, next seq
        self.scenario_count = 0

    def _rank(self, scenario: str) -> tuple[int, int]:
        """The scenario's rank and its next sample's sequence number (a scenario may come back)."""
        if self._last is not None and self._last[0] == scenario:
            return self._last[1], self._last[2]
        found = self._db.execute("SELECT rank FROM scenarios WHERE name = ?", [scenario]).fetchone()
        if found is None:
            rank = self.scenario_count
            self._db.execute("INSERT INTO scenarios VALUES (?, ?)", [scenario, rank])
            self.scenario_count += 1
            return rank, 0
        (seq,) = self._db.execute("SELECT count(*) FROM samples WHERE rank = ?", [found[0]]).fetchone()
        return int(found[0]), int(seq)

    def add(self, scenario: str, sample: Sample) -> None:
        rank, seq = self._rank(scenario)
        body = pickle.dumps(sample, protocol=pickle.HIGHEST_PROTOCOL)
        self._db.execute("INSERT INTO samples VALUES (?, ?, ?)", [rank, seq, body])
        self._last = (scenario, rank, seq + 1)

    def scenarios(self) -> Iterator[str]:
        """The scenarios with a sample, in order of first appearance."""
        for (name,) in self._db.execute("SELECT name FROM scenarios ORDER BY rank"):
            yield name

    def samples(self, scenarios: Collection[str], *, inside: bool) -> Iterator[Sample]:
        """The samples of the scenarios in ``scenarios`` (``inside``) or of the others, by scenario
        (first appearance) then in the order they came."""
        ranks = set()
        for name in scenarios:  # a few (the held-out ones)
            found = self._db.execute("SELECT rank FROM scenarios WHERE name = ?", [name]).fetchone()
            if found is not None:
                ranks.add(int(found[0]))
        after: tuple[int, int] = (-1, -1)
        while True:  # keyset pages: each query reads a few rows of the B-tree, none is held open
            rows = self._db.execute(
                "SELECT rank, seq, body FROM samples WHERE (rank, seq) > (?, ?) ORDER BY rank, seq LIMIT ?",
                [*after, _READ_ROWS],
            ).fetchall()
            if not rows:
                return
            for rank, _seq, body in rows:
                if (rank in ranks) == inside:
                    yield pickle.loads(body)
            after = (rows[-1][0], rows[-1][1])

    def close(self) -> None:
        self._db.close()
        self._folder.cleanup()
