"""The run record ``runs/<run_id>.json``: a strict model of the fields the code reads.

A record is untrusted like every file of the store: it is accepted only when :class:`RunRecord`
accepts it. The model names the fields readers use (``status`` and the ``count_*`` totals in
reports and ``dead_runs``, ``config`` to find a run's dataset, ``locks`` and ``pid`` to tell a
dead run) with their types, strictly (``"3"`` is no count, ``true`` is no pid); fields it does not
name are allowed, so that a record written by a newer version still reads. A record the model
refuses is a broken record (``integrity.py``): refused by readers, quarantined by
``store check --repair``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, ValidationError, model_validator


class ShardField(BaseModel):
    model_config = ConfigDict(strict=True, extra="allow")

    index: int
    count: int


class RunRecord(BaseModel):
    model_config = ConfigDict(strict=True, extra="allow")

    run_id: str
    status: Literal["running", "completed", "interrupted", "failed", "crashed"]
    started_at: str | None = None
    finished_at: str | None = None
    crash_noticed_at: str | None = None
    host: str | None = None
    pid: int | None = None
    locks: list[str] | None = None
    shard: ShardField | None = None
    config: dict[str, Any] | None = None
    model: dict[str, Any] | None = None
    engine_info: dict[str, Any] | None = None
    versions: dict[str, Any] | None = None
    elapsed_s: float | None = None
    error: str | None = None
    executor: str | None = None
    cluster: dict[str, Any] | None = None

    @model_validator(mode="after")
    def _counts_are_ints(self) -> RunRecord:
        for name, value in (self.model_extra or {}).items():
            if name.startswith("count_") and (type(value) is not int):
                raise ValueError(f"{name} is {type(value).__name__}, expected an integer")
        return self


def _where(error: Any) -> str:
    return ".".join(str(part) for part in error["loc"]) or "record"


def run_record_error(record: dict[str, Any], file_stem: str) -> str | None:
    """Why ``record`` (read from ``runs/<file_stem>.json``) is no run record, or None.

    The reason names the fields and what was expected, never the values (they are untrusted text).
    """
    try:
        RunRecord.model_validate(record)
    except ValidationError as exc:
        errors = exc.errors(include_url=False, include_input=False)
        first = "; ".join(f"{_where(e)}: {e['msg'].removeprefix('Value error, ')}" for e in errors[:3])
        more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
        return f"wrong fields: {first}{more}"
    if record["run_id"] != file_stem:
        return "its run_id is not its file name"
    return None
