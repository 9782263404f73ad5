"""One table from exception types to exit codes and one-line messages with a next step.

Tracebacks are shown only when ``POUTINE_LABEL_DEBUG=1``.

Exit codes (documented in the README):

====  ==========================================================================
0     success
1     bad input, configuration or plugin problem (the message says what to fix)
2     command-line usage error (Click's own code)
3     the caption store is missing, corrupt or of another format version, or another run writes the same frames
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

from poutine_label.errors import (
    ConfigError,
    DatasetError,
    EngineError,
    MissingExtraError,
    PluginError,
    PoutineError,
    StoreError,
)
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

# (type, exit code, label, default next step)
ERROR_TABLE: list[tuple[type[BaseException], int, str, str]] = [
    (MissingExtraError, EXIT_ERROR, "missing dependency", "install the extra named above"),
    (DatasetError, EXIT_ERROR, "bad input", "fix or remove that record, or drop --strict to skip it"),
    (ConfigError, EXIT_ERROR, "configuration", "see --help for the option"),
    (PluginError, EXIT_ERROR, "plugin", "run `poutine-label datasets list` or `poutine-label engines list`"),
    (StoreError, EXIT_STORE, "store", "check the --store path"),
    (EngineError, EXIT_ENGINE, "engine", "fix the engine problem and re-run the same command: it resumes"),
    (PoutineError, EXIT_ERROR, "error", "see --help"),
    (FileNotFoundError, EXIT_ERROR, "file not found", "check the path"),
    (PermissionError, EXIT_ERROR, "permission denied", "check the path's permissions"),
]


def debug_enabled() -> bool:
    return os.environ.get("POUTINE_LABEL_DEBUG", "") not in ("", "0", "false", "no")


def _first_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message ("" when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


def report_exception(exc: BaseException) -> int:
    """Print the one-line message (and the traceback in debug mode) to stderr; return the exit code."""
    if debug_enabled():
        traceback.print_exception(exc, file=sys.stderr)
        details = getattr(exc, "details", None)  # a traceback from another process (a feeder worker)
        if isinstance(details, str):
            print(details, file=sys.stderr)
    if is_read_error(exc):  # DuckDB reads only the store's files: what it cannot read is corrupt
        first = _first_line(exc) or type(exc).__name__
        exc = StoreError(f"a store file could not be read: {first}", hint=STORE_READ_HINT)
    for exc_type, code, label, default_hint in ERROR_TABLE:
        if isinstance(exc, exc_type):
            hint = getattr(exc, "hint", None) or default_hint
            message = _first_line(exc) or type(exc).__name__
            print(f"error ({label}): {message}", file=sys.stderr)
            print(f"  next step: {hint}", file=sys.stderr)
            return code
    print(f"error (unexpected): {type(exc).__name__}: {_first_line(exc)}", file=sys.stderr)
    print("  next step: re-run with POUTINE_LABEL_DEBUG=1 for the traceback, and report it", file=sys.stderr)
    return EXIT_ERROR
