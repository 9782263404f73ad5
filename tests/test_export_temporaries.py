"""An export never leaves a temporary or a half-written file: not on an exception, not on SIGTERM,
and what a SIGKILLed export left is removed by the next export into the folder (only that)."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from poutine_label.cli.main import app
from poutine_label.export.formats.base import FormatWriter
from poutine_label.export.tmpfiles import HOST, stale_temporaries, temporary_for

FORMATS = ["swift", "llamafactory", "trl", "verl"]


def temporaries(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.name.endswith(".tmp"))


def sft(runner, demo_dataset, out: Path, *extra: str):
    args = ["export", "sft", "-d", "frames-jsonl", "--root", str(demo_dataset.root), "--out", str(out)]
    return runner.invoke(app, [*args, *extra])


def test_temporaries_are_named_by_host_and_pid(tmp_path):
    tmp = temporary_for(tmp_path / "sft.jsonl")
    assert tmp.parent == tmp_path and tmp.name == f".sft.jsonl.{HOST}.{os.getpid()}.tmp"


@pytest.mark.parametrize("fmt", FORMATS)
def test_an_exception_mid_write_leaves_no_temporary_and_no_record_file(
    runner, demo_dataset, tmp_path, monkeypatch, fmt
):
    original = FormatWriter.add

    def fail_on_the_third(self, sample):
        original(self, sample)
        if self.count == 3:
            assert self.tmp.exists() or fmt in ("trl", "verl")  # Parquet may not have flushed yet
            raise RuntimeError("injected failure after three records")

    monkeypatch.setattr(FormatWriter, "add", fail_on_the_third)
    out = tmp_path / "out"
    result = sft(runner, demo_dataset, out, "-f", fmt)
    assert result.exit_code == 1 and "injected failure after three records" in result.stderr
    assert temporaries(out) == []
    assert sorted(p.name for p in out.iterdir()) == ["images"]  # no record file, no manifest


def test_a_full_disk_mid_image_leaves_no_temporary_and_no_half_image(
    runner, demo_dataset, tmp_path, monkeypatch
):
    real_write_bytes = Path.write_bytes
    images: list[Path] = []

    def half_then_full(self, data):
        if self.name.endswith(".tmp") and len(images) == 2:
            with open(self, "wb") as fh:
                fh.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as write() raises it: no file name
        images.append(self)
        return real_write_bytes(self, data)

    monkeypatch.setattr(Path, "write_bytes", half_then_full)
    out = tmp_path / "out"
    result = sft(runner, demo_dataset, out)
    first = result.stderr.splitlines()[0]  # the image named, not "skipped bad input"
    assert (
        result.exit_code == 3
        and first.startswith(f"error (disk full): {out}/images/")
        and first.endswith(".jpg")
    )
    assert temporaries(out) == []
    written = [p for p in out.rglob("*.jpg")]
    assert len(written) == 2  # the two complete images, not the half one


@pytest.mark.parametrize(
    ("signum", "code"), [(signal.SIGTERM, 143), (signal.SIGHUP, 129)], ids=["TERM", "HUP"]
)
def test_sigterm_or_sighup_mid_write_removes_the_temporaries(
    runner, demo_dataset, tmp_path, monkeypatch, signum, code
):
    original = FormatWriter.add

    def signalled_on_the_second(self, sample):
        original(self, sample)
        if self.count == 2:
            os.kill(os.getpid(), signum)  # a real signal, handled in the main thread

    monkeypatch.setattr(FormatWriter, "add", signalled_on_the_second)
    before = signal.getsignal(signum)
    out = tmp_path / "out"
    result = sft(runner, demo_dataset, out)
    assert result.exit_code == code, result.output
    assert (
        f"export stopped by {signal.Signals(signum).name}" in result.stderr
        and "Traceback" not in result.output
    )
    assert temporaries(out) == [] and not (out / "sft.jsonl").exists()
    assert signal.getsignal(signum) is before  # the handler is the export's only


def _killed_mid_write(path: Path) -> Path:
    """Write ``path`` in a real process that is SIGKILLed halfway: its temporary stays behind."""
    code = (
        "import os, sys; from pathlib import Path; from poutine_label.export.tmpfiles import write_atomic; "
        "write_atomic(Path(sys.argv[1]), lambda tmp: (tmp.write_text('half'), os.kill(os.getpid(), 9)))"
    )
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")]),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run([sys.executable, "-c", code, str(path)], env=env, timeout=60)
    assert proc.returncode == -signal.SIGKILL
    (left,) = [p for p in path.parent.iterdir() if p.name.startswith(f".{path.name}.")]
    return left


def test_the_next_export_removes_what_a_killed_one_left_and_nothing_else(runner, demo_dataset, tmp_path):
    out = tmp_path / "out"
    killed = [_killed_mid_write(out / "sft.jsonl"), _killed_mid_write(out / "images" / "ab" / "cd.jpg")]
    assert stale_temporaries(out) == sorted(killed)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        alive = out / f".other.jsonl.{HOST}.{sleeper.pid}.tmp"  # another export still writing
        elsewhere = out / f".other.jsonl.another-host.{killed[0].name.split('.')[-2]}.tmp"  # shared folder
        unrelated = out / "notes.tmp"
        for path in (alive, elsewhere, unrelated):
            path.write_text("keep")
        result = sft(runner, demo_dataset, out)
        assert result.exit_code == 0, result.output
        summary = json.loads(result.stdout)
        assert summary["stale_temporaries_removed"] == sorted(p.relative_to(out).as_posix() for p in killed)
        assert not any(p.exists() for p in killed)
        assert all(p.read_text() == "keep" for p in (alive, elsewhere, unrelated))
        assert (out / "sft.jsonl").is_file()
    finally:
        sleeper.kill()
        sleeper.wait()
