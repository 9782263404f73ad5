"""What reaches a terminal: text from answers, datasets and file names is shown with its control
characters escaped (never as raw bytes a terminal acts on), Rich markup in it is printed
literally, JSON output stays JSON, and a full disk is one line with a next step."""

from __future__ import annotations

import errno
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import duckdb
import pytest

from poutine_label.cli.errors import EXIT_STORE, report_exception
from poutine_label.cli.main import app
from poutine_label.cli.output import SafeConsole, json_text, safe_text, table
from poutine_label.errors import StoreError
from poutine_label.pipeline import RunConfig, run
from poutine_label.store import CaptionStore

# an answer that clears the screen, retitles the window, hides text with a NUL, reverses what
# follows (RLO), starts a C1 CSI sequence, and carries Rich markup and an emoji code
ANSWER = "Clear\x1b[2J road\x1b]0;pwned\x07 ahead\x00 \u202eevil [bold red]loud[/] \x9b31m :smile: ok"
# what of it a caption may hold (the answer policy refuses C0/C1 controls in a caption, so the
# run stores ANSWER as a failure's raw text only): bidi overrides, Rich markup, an emoji code
CAPTION = "Clear road ahead \u202eevil [bold red]loud[/] :smile: ok"
CATEGORY = "Cat\x1b[31m\u2066egory\x7f"
# raw characters that must never reach stdout or stderr, and how each is shown instead
RAW = {
    "\x1b": "\\x1b",
    "\x07": "\\x07",
    "\x00": "\\x00",
    "\u202e": "\\u202e",
    "\x9b": "\\x9b",
    "\u2066": "\\u2066",
    "\x7f": "\\x7f",
}


def assert_no_raw(*outputs: bytes) -> None:
    for out in outputs:
        for char in RAW:
            assert char.encode("utf-8", "surrogatepass") not in out, f"raw {char!r} in {out[:300]!r}"


@pytest.mark.parametrize(
    ("char", "shown"),
    [*RAW.items(), ("\r", "\\x0d"), ("\x85", "\\x85"), ("\u2028", "\\u2028"), ("\ud800", "\\ud800")],
)
def test_safe_text_escapes_what_a_terminal_acts_on(char, shown):
    text = safe_text(f"a{char}b")
    assert text == f"a{shown}b" and safe_text(text) == text  # printable ASCII: escaping twice is a no-op
    text.encode("utf-8")  # a lone surrogate no longer breaks the encoding


def test_safe_text_keeps_ordinary_text_tabs_and_newlines_where_layout_allows():
    plain = "Éléphant 中文 🚗 C:\\path [x] tab\there"
    assert safe_text(plain) == plain
    assert safe_text("one\ntwo") == "one\\x0atwo" and safe_text("one\ntwo", multiline=True) == "one\ntwo"
    assert safe_text(None) == "None" and safe_text(3) == "3"


def test_json_text_stays_json_and_always_encodes():
    data = {"answer": ANSWER, "surrogate": "x\udcff", "key\u202e": ["\x85", 1.5]}
    text = json_text(data, indent=2)
    assert json.loads(text) == data
    assert_no_raw(text.encode("utf-8"))
    assert "\\u202e" in text and "\\udcff" in text and "\\u009b" in text


def test_the_consoles_print_every_string_literally():
    """What the commands print through the console (a message, a rule's title, a table's title,
    header and cells) never carries a raw control character, markup or an emoji code."""
    buf = io.StringIO()
    console = SafeConsole(file=buf, width=400, markup=False, emoji=False, highlight=False)
    console.print(f"skipped bad input: {ANSWER}")
    console.print(f"skipped bad input: {ANSWER}", markup=True, emoji=True)  # a caller's flags do not matter
    console.rule(f"user ({ANSWER})")
    console.print(table(f"run {ANSWER}", [f"h {ANSWER}"], [[ANSWER], [1.25], [None]]))
    out = buf.getvalue()
    assert_no_raw(out.encode())
    assert out.count("[bold red]loud[/]") == 6 and out.count(":smile:") == 6 and "😄" not in out
    assert out.count("Clear\\x1b[2J road\\x1b]0;pwned\\x07 ahead\\x00 \\u202eevil") == 6


@pytest.fixture
def hostile_store(demo_dataset, tmp_path, scripted_engine) -> Path:
    """A store written by a real run whose answers and dataset carry terminal escapes, and a
    failure row (written through the store's writer) whose detail and raw text do too."""
    root = tmp_path / "data"
    shutil.copytree(demo_dataset.root, root)
    records = [json.loads(line) for line in (root / "frames.jsonl").read_text().splitlines()]
    (root / "frames.jsonl").write_text(
        "".join(json.dumps({**r, "category": CATEGORY}) + "\n" for r in records)
    )
    store_dir = tmp_path / "store"
    report = run(
        RunConfig(
            dataset="frames-jsonl",
            root=root,
            store=store_dir,
            engine="scripted",
            model="scripted-model",
            engine_options={"explanation": CAPTION, "yes": "pedestrian"},
        )
    )
    assert report.captions == 6
    writer = CaptionStore.open(store_dir).writer("hostile-failures")
    writer.add(
        "failures",
        {
            "caption_id": "b2:" + "0" * 64,
            "frame_key": "demo/train/demo-00-straight/0",
            "dataset": "demo",
            "split": "train",
            "scenario_id": "demo-00-straight",
            "frame_index": 0,
            "reason": "schema",
            "detail": "bad answer: " + ANSWER,
            "raw_text": ANSWER,
            "attempts": 3,
        },
    )
    writer.close()
    return store_dir


KEY = "demo/train/demo-00-straight/0"
TABLE_COMMANDS = {
    "summary": ["summary"],
    "show": ["show", KEY],
    "sample": ["sample", "--by-key", "-n", "2"],
    "sql": ["sql", "SELECT category, explanation FROM captions ORDER BY frame_key LIMIT 2"],
    "sql-failures": ["sql", "SELECT detail, raw_text FROM failures"],
}


@pytest.mark.parametrize("name", TABLE_COMMANDS)
def test_inspect_tables_escape_answers_and_dataset_text(runner, hostile_store, name):
    result = runner.invoke(app, ["inspect", *TABLE_COMMANDS[name], "--store", str(hostile_store)])
    assert result.exit_code == 0, result.output
    assert_no_raw(result.stdout_bytes, result.stderr_bytes)
    shown = result.stdout
    if name == "summary":
        assert "Cat\\x1b[31m\\u2066egory\\x7f" in shown  # captions by group
    elif name == "sql-failures":
        assert "Clear\\x1b[2J" in shown and "\\u202eevil" in shown and "\\x9b31m" in shown
    else:
        assert "\\u202eevil" in shown  # the caption's text
    if name in ("show", "sql", "sql-failures"):  # the whole text is shown (not shortened)
        assert "[bold red]loud[/]" in shown and ":smile:" in shown


@pytest.mark.parametrize("name", ["show", "sample", "sql-failures"])
def test_inspect_json_keeps_the_values_and_no_raw_byte(runner, hostile_store, name):
    args = ["inspect", *TABLE_COMMANDS[name], "--store", str(hostile_store), "--format", "json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert_no_raw(result.stdout_bytes, result.stderr_bytes)
    data = json.loads(result.stdout)
    if name == "show":
        value = data["captions"][0]["explanation"]
    elif name == "sample":
        value = data[0]["explanation"]
    else:
        value = data[0]["raw_text"]
    assert value == (ANSWER if name == "sql-failures" else CAPTION)  # the value is kept exactly


def test_a_real_process_writes_escaped_paths_and_never_crashes_on_a_surrogate(hostile_store, tmp_path):
    """``inspect report`` to a folder whose name has undecodable bytes and escapes: its path is
    printed in the table and the JSON, through a real process's strict UTF-8 stdout."""
    out = tmp_path / "rep\udcff\x1b[2J\u202e"
    env = {**os.environ, "PYTHONIOENCODING": "utf-8:strict", "NO_COLOR": "1", "COLUMNS": "300"}
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parents[1]), env.get("PYTHONPATH", "")])
    for fmt in ("table", "json"):
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "poutine_label",
                "inspect",
                "report",
                "--store",
                str(hostile_store),
                "--out",
                str(out),
                "--limit",
                "2",
                "--format",
                fmt,
            ],
            capture_output=True,
            env=env,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr.decode(errors="replace")
        assert_no_raw(proc.stdout, proc.stderr)
        assert b"rep\\udcff\\x1b[2J\\u202e" in proc.stdout or b"rep\\udcff\\u001b[2J\\u202e" in proc.stdout
        if fmt == "json":
            assert json.loads(proc.stdout)["file"] == str(out / "index.html")


def test_error_messages_escape_the_file_names_and_records_they_name(runner, tmp_path):
    root = tmp_path / "data\x1b]0;pwned\x07\u202e"
    root.mkdir()
    result = runner.invoke(app, ["datasets", "dump", "frames-jsonl", "--root", str(root), "--strict"])
    assert result.exit_code == 1
    assert_no_raw(result.stdout_bytes, result.stderr_bytes)
    first, hint = result.stderr.splitlines()
    assert first.startswith("error (bad input): ") and "data\\x1b]0;pwned\\x07\\u202e" in first
    assert hint.strip().startswith("next step:")
    skipped = runner.invoke(app, ["datasets", "dump", "frames-jsonl", "--root", str(root)])
    assert skipped.exit_code == 0 and "skipped: " in skipped.stderr and "\\u202e" in skipped.stderr
    assert_no_raw(skipped.stderr_bytes)


def test_dump_json_lines_stay_json_with_dataset_control_characters(runner, demo_dataset, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(demo_dataset.root, root)
    records = [json.loads(line) for line in (root / "frames.jsonl").read_text().splitlines()]
    (root / "frames.jsonl").write_text(
        "".join(json.dumps({**r, "category": CATEGORY}) + "\n" for r in records)
    )
    result = runner.invoke(app, ["datasets", "dump", "frames-jsonl", "--root", str(root), "--limit", "2"])
    assert result.exit_code == 0, result.output
    assert_no_raw(result.stdout_bytes)
    rows = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(rows) == 2 and all(r["category"] == CATEGORY for r in rows)


def _report(exc: BaseException, capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    code = report_exception(exc)
    return code, capsys.readouterr().err.splitlines()


def test_disk_full_is_one_line_naming_the_file(capsys, monkeypatch):
    monkeypatch.delenv("POUTINE_LABEL_DEBUG", raising=False)
    full = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/data/out/.sft.jsonl.h.1.tmp")
    code, lines = _report(full, capsys)
    assert code == EXIT_STORE == 3 and lines[0] == "error (disk full): /data/out/.sft.jsonl.h.1.tmp"
    assert len(lines) == 2 and "free space" in lines[1] and "re-run" in lines[1]
    quota = OSError(errno.EDQUOT, os.strerror(errno.EDQUOT))
    code, lines = _report(quota, capsys)
    assert code == 3 and lines[0].startswith("error (disk full): ") and "Errno" in lines[0]
    # raised from one (a library wrapping it), or said in words (DuckDB's spill files)
    try:
        try:
            raise full
        except OSError as inner:
            raise RuntimeError("writing the report failed") from inner
    except RuntimeError as wrapped:
        code, lines = _report(wrapped, capsys)
    assert code == 3 and lines[0] == "error (disk full): /data/out/.sft.jsonl.h.1.tmp"
    words = duckdb.IOException('Could not write file "/tmp/x/duckdb_temp": No space left on device')
    code, lines = _report(words, capsys)
    assert code == 3 and lines[0].startswith("error (disk full): ") and "duckdb_temp" in lines[0]
    # the store's own errors name the store and keep their own message and hint
    own = StoreError("store /s is full", hint="free space under /s")
    own.__cause__ = full
    code, lines = _report(own, capsys)
    assert code == 3 and lines == ["error (store): store /s is full", "  next step: free space under /s"]
    # another OSError is no disk full
    code, lines = _report(OSError(errno.EIO, "Input/output error"), capsys)
    assert code == 1 and lines[0].startswith("error (unexpected): OSError")


def test_disk_full_mid_export_exits_3_in_one_line_and_leaves_no_temporary(
    runner, demo_dataset, tmp_path, monkeypatch
):
    from poutine_label.export.formats.base import JsonLinesWriter

    written = []

    def full_after_two(self, record):
        if len(written) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as write() raises it: no file name
        written.append(record)
        self._fh.write(json.dumps(record) + "\n")

    monkeypatch.setattr(JsonLinesWriter, "_append", full_after_two)
    out = tmp_path / "export"
    args = ["export", "sft", "-d", "frames-jsonl", "--root", str(demo_dataset.root), "--out", str(out)]
    result = runner.invoke(app, args)
    assert result.exit_code == 3, result.output
    first, hint = result.stderr.splitlines()
    assert first == f"error (disk full): {out}/sft.jsonl"
    assert "free space" in hint and "Errno" not in result.stderr
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert not (out / "sft.jsonl").exists()


def test_disk_full_writing_a_report_is_one_line_and_leaves_no_temporary(
    runner, hostile_store, tmp_path, monkeypatch
):
    real_write_text = Path.write_text

    def full(self, *args, **kwargs):
        if self.name.endswith(".tmp"):
            real_write_text(self, "<html>half")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write_text(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full)
    out = tmp_path / "report"
    result = runner.invoke(app, ["inspect", "report", "--store", str(hostile_store), "--out", str(out)])
    assert result.exit_code == 3 and result.stderr.startswith("error (disk full): ")
    assert len(result.stderr.splitlines()) == 2 and "unexpected" not in result.stderr
    assert sorted(p.name for p in out.iterdir()) == []
