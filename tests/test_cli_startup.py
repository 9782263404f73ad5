"""CLI start-up: a command's module is imported only when that command runs (``cli/lazy.py``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from poutine_label.cli.main import COMMANDS, app

ROOT = Path(__file__).resolve().parents[1]
HEAVY = (
    "duckdb",
    "pyarrow",
    "numpy",
    "scipy",
    "torch",
    "transformers",
    "PIL",
    "poutine_label.store",
    "poutine_label.plugins",
    "poutine_label.export",
    "poutine_label.audit",
    "poutine_label_covla",
    "poutine_label_wod_e2e",
)
PROBE = """
import json, sys
from poutine_label.cli.main import main
sys.argv = ["poutine-label", *json.loads(sys.argv[1])]
try:
    main()
except SystemExit:
    pass
heavy = sorted(m for m in sys.modules if any(m == h or m.startswith(h + ".") for h in HEAVY))
print(json.dumps(heavy), file=sys.stderr)
"""


def _modules_after(*args: str) -> list[str]:
    """The heavy modules a fresh interpreter holds after ``poutine-label ARGS``."""
    env = {**os.environ, "NO_COLOR": "1", "COLUMNS": "120"}
    result = subprocess.run(
        [sys.executable, "-c", f"HEAVY = {HEAVY!r}\n{PROBE}", json.dumps(list(args))],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        check=True,
    )
    return json.loads(result.stderr.strip().splitlines()[-1])


@pytest.mark.parametrize("args", [("--help",), ("--version",), ()])
def test_root_help_and_version_import_nothing_heavy(args):
    assert _modules_after(*args) == []


def test_a_command_imports_its_own_module_and_not_the_others():
    loaded = _modules_after("engines", "list", "--format", "json")
    assert "poutine_label.plugins" in loaded  # the command did run
    for other in ("duckdb", "scipy", "torch", "poutine_label.export", "poutine_label.audit"):
        assert not any(m == other or m.startswith(other + ".") for m in loaded), (other, loaded)


def _first_paragraph(text: str | None) -> str:
    return " ".join((text or "").split("\n\n")[0].split())


@pytest.mark.parametrize("row", COMMANDS, ids=lambda row: row.name)
def test_each_rows_help_line_is_its_commands_own(row):
    command = row.load()
    assert command.name == row.name
    assert _first_paragraph(command.short_help or command.help) == row.help


def test_root_help_lists_every_command_and_a_command_still_runs():
    runner = CliRunner()
    listing = runner.invoke(app, ["--help"], env={"NO_COLOR": "1", "COLUMNS": "200"})
    assert listing.exit_code == 0
    for row in COMMANDS:
        assert row.name in listing.output and row.help in listing.output
    sub = runner.invoke(app, ["inspect", "--help"], env={"NO_COLOR": "1", "COLUMNS": "200"})
    assert sub.exit_code == 0 and "summary" in sub.output
    unknown = runner.invoke(app, ["no-such-command"], env={"NO_COLOR": "1", "COLUMNS": "200"})
    assert unknown.exit_code == 2
    group = typer.main.get_command(app)
    assert list(group.commands) == [row.name for row in COMMANDS]  # type: ignore[attr-defined]
