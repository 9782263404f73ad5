"""One table from exception types to exit codes and one-line messages with a next step.

Tracebacks are shown only when ``POUTINE_LABEL_DEBUG=1``. Messages can carry a file name or a
record's text from a dataset, or an answer: they are printed through
:func:`~poutine_label.cli.output.safe_text` (control characters escaped, one line).

A full disk or quota (``OSError`` ENOSPC / EDQUOT, or DuckDB's I/O error saying so) anywhere in an
unexpected exception's chain is one line, ``error (disk full): PATH``, exit code 3: the store's
own writes say which store (a :class:`StoreError`), this is the safety net for any other write
(an export, a report, DuckDB's spill files).

Exit codes (documented in the README):

====  ==========================================================================
0     success
1     bad input, configuration or plugin problem (the message says what to fix)
2     command-line usage error (Click's own code)
3     the caption store is missing, corrupt or of another format version, or another run writes the same
      frames; or a disk is full (the message names the file, the next step says what to free)
4     the engine failed; every finished caption is stored and a re-run resumes
129   stopped by SIGHUP (drained as for Ctrl-C); every finished caption is stored and a re-run resumes
130   interrupted (Ctrl-C); every finished caption is stored and a re-run resumes
143   stopped by SIGTERM (``scancel``, preemption, Kubernetes; drained as for Ctrl-C), likewise
====  ==========================================================================
"""

from __future__ import annotations

import os
import sys
import traceback

from poutine_label.audit.sql import QueryError
from poutine_label.cli.output import safe_text
from poutine_label.errors import (
    ConfigError,
    DatasetError,
    EngineError,
    MissingExtraError,
    ModelUnavailableError,
    PluginError,
    PoutineError,
    StoreError,
    exception_chain,
)
from poutine_label.export.samples import ExportError
from poutine_label.store.diskio import DISK_FULL_ERRNOS
from poutine_label.store.integrity import is_read_error

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_STORE = 3
EXIT_ENGINE = 4
EXIT_HANGUP = 129  # 128 + SIGHUP, as a shell reports a process its signal ended
EXIT_INTERRUPTED = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM
_EXIT_BY_SIGNAL = {"SIGHUP": EXIT_HANGUP, "SIGINT": EXIT_INTERRUPTED, "SIGTERM": EXIT_TERMINATED}


def interrupted_exit_code(stopped_by: str | None) -> int:
    """The exit code of a run stopped by the signal named ``stopped_by`` (None: Ctrl-C's)."""
    return _EXIT_BY_SIGNAL.get(stopped_by or "SIGINT", EXIT_INTERRUPTED)


STORE_READ_HINT = (
    "run `poutine-label store check --deep --store DIR`, then `--repair` to quarantine what is bad"
)

DISK_FULL_HINT = (
    "free space on that disk (or raise the quota) and re-run the same command: "
    "a run resumes from what it stored, an export writes its files again"
)


class DiskFull(Exception):
    """A write that found its disk (or quota) full; the message is the file, when known."""


# (type, exit code, label, default next step); the label names the kind in a user's words, and
# the base class alone has none: ``error: ...``, never ``error (error): ...``
ERROR_TABLE: list[tuple[type[BaseException], int, str | None, str]] = [
    (DiskFull, EXIT_STORE, "disk full", DISK_FULL_HINT),
    (MissingExtraError, EXIT_ERROR, "missing dependency", "install the extra named above"),
    (ModelUnavailableError, EXIT_ERROR, "model not available", "check --model"),
    (QueryError, EXIT_ERROR, "SQL", "see `poutine-label inspect sql --help`"),
    (ExportError, EXIT_ERROR, "export", "nothing was written for this export"),
    (DatasetError, EXIT_ERROR, "bad input", "fix or remove that record, or drop --strict to skip it"),
    (ConfigError, EXIT_ERROR, "configuration", "see --help for the option"),
    (PluginError, EXIT_ERROR, "plugin", "run `poutine-label datasets list` or `poutine-label engines list`"),
    (StoreError, EXIT_STORE, "store", "check the --store path"),
    (EngineError, EXIT_ENGINE, "engine", "fix the engine problem and re-run the same command: it resumes"),
    (PoutineError, EXIT_ERROR, None, "see --help"),
    (FileNotFoundError, EXIT_ERROR, "file not found", "check the path"),
    (PermissionError, EXIT_ERROR, "permission denied", "check the path's permissions"),
]


def debug_enabled() -> bool:
    return os.environ.get("POUTINE_LABEL_DEBUG", "") not in ("", "0", "false", "no")


def _first_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message ("" when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


def _is_disk_full(exc: BaseException) -> bool:
    if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
        return True
    # DuckDB and Arrow say it in words (DuckDB's IOException is no OSError; Arrow may drop errno)
    text = str(exc)
    return any(os.strerror(code) in text for code in DISK_FULL_ERRNOS)


def disk_full(exc: BaseException) -> DiskFull | None:
    """The :class:`DiskFull` that an unexpected ``exc`` is or was raised from; None otherwise (the
    library's own errors name what failed and what to do, a full store included)."""
    if isinstance(exc, PoutineError):
        return None
    for cause in exception_chain(exc):
        if _is_disk_full(cause):
            name = getattr(cause, "filename", None) or getattr(cause, "filename2", None)
            if isinstance(name, str | bytes | os.PathLike):
                return DiskFull(os.fsdecode(name))
            return DiskFull(_first_line(cause) or "no space left on device")
    return None


def report_exception(exc: BaseException) -> int:
    """Print the one-line message (and the traceback in debug mode) to stderr; return the exit code."""
    if debug_enabled():
        text = "".join(traceback.format_exception(exc))
        details = getattr(exc, "details", None)  # a traceback from another process (a feeder worker)
        if isinstance(details, str):
            text += details + "\n"
        sys.stderr.write(safe_text(text, multiline=True))
    full = disk_full(exc)
    if full is not None:
        exc = full
    elif is_read_error(exc):  # DuckDB reads only the store's files: what it cannot read is corrupt
        first = _first_line(exc) or type(exc).__name__
        exc = StoreError(f"a store file could not be read: {first}", hint=STORE_READ_HINT)
    for exc_type, code, label, default_hint in ERROR_TABLE:
        if isinstance(exc, exc_type):
            hint = getattr(exc, "hint", None) or default_hint
            message = _first_line(exc) or type(exc).__name__
            kind = f"error ({label})" if label else "error"
            print(safe_text(f"{kind}: {message}"), file=sys.stderr)
            print(safe_text(f"  next step: {hint}"), file=sys.stderr)
            return code
    print(safe_text(f"error (unexpected): {type(exc).__name__}: {_first_line(exc)}"), file=sys.stderr)
    print("  next step: re-run with POUTINE_LABEL_DEBUG=1 for the traceback, and report it", file=sys.stderr)
    return EXIT_ERROR
