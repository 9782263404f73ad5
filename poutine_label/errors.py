"""Typed errors. The CLI turns each into a one-line message with a next step (``cli/errors.py``).

Every error carries an optional ``hint``: what the user should do next.
"""

from __future__ import annotations


class PoutineError(Exception):
    """Base class of the errors poutine-label reports to users."""

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(message)
        self.hint = hint


class ConfigError(PoutineError):
    """A bad option, prompt folder or configuration value."""


class PluginError(PoutineError):
    """A plugin could not be found, loaded, or two plugins share a name."""


class DatasetError(PoutineError):
    """Bad input data: names the file, the record and the reason."""

    def __init__(self, file: str, record: str, reason: str, *, hint: str | None = None) -> None:
        where = f"{file} [{record}]" if record else file
        super().__init__(f"{where}: {reason}", hint=hint)
        self.file = file
        self.record = record
        self.reason = reason


class StoreError(PoutineError):
    """The caption store is missing, corrupt, or of another format version."""


class EngineError(PoutineError):
    """An inference engine failed (not a bad answer: those become failure records)."""


class ModelUnavailableError(ConfigError, EngineError):
    """A model that cannot be loaded from here: no such folder, not in the hub cache, or the hub
    refused it or could not be reached. The message names the model and where it was looked for.

    The user fixes ``--model`` (exit 1, as for a :class:`ConfigError`); it is an
    :class:`EngineError` too, so that an engine that finds out at its first request (vLLM) stops
    the run as a dead engine does instead of failing each request."""


class MissingExtraError(PoutineError):
    """An optional dependency is not installed."""

    def __init__(self, package: str, extra: str) -> None:
        super().__init__(
            f"this needs the {package!r} package, which is not installed",
            hint=f"pip install 'poutine-label[{extra}]'",
        )
        self.package = package
        self.extra = extra


def exception_chain(exc: BaseException) -> list[BaseException]:
    """``exc`` and the exceptions it was raised from or while handling, each once (at most 32)."""
    seen: list[BaseException] = []
    current: BaseException | None = exc
    while current is not None and not any(current is s for s in seen) and len(seen) < 32:
        seen.append(current)
        current = current.__cause__ or current.__context__
    return seen
