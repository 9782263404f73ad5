"""One writer per frame set: OS file locks under ``STORE/locks/``, and the runs that died.

Two runs that would ask the same frames with the same configuration (same caption ids) must not
run at once: each would caption everything and the second copy is wasted GPU time. A run holds,
for its whole life, an exclusive ``flock`` on one file per *scope* (one scope per split it walks:
dataset, split, model identity, sampling, image policy, schema; the caller hashes them into the
scope key) and shard::

    STORE/locks/<scope>/gate                 held for a moment while a run takes its locks
    STORE/locks/<scope>/shard-<I>of<N>.lock  held by the run of shard I/N; holds its run id, host, pid

Shards ``I/N`` of one count run side by side (they ask disjoint frames). Shards of different
counts overlap (0/2 and 0/3 share frames), so a run also probes the other counts' files of its
scope and refuses to start while one is held. Taking one's own lock and probing the others happen
under the scope's ``gate`` lock, so two runs starting at once cannot both miss each other.

The kernel releases a ``flock`` when its process dies, ``kill -9`` included: the next run starts
(and resumes) without any clean-up, and a run record that still says ``running`` while no live
process holds its lock is a dead run (:func:`dead_runs`), which :func:`mark_crashed` turns into
``crashed``. The lock files stay (a few hundred bytes each); deleting them while no run is
writing is harmless.

Besides, every :class:`~poutine_label.store.writer.StoreWriter` holds ``STORE/locks/store.lock``
shared for its life, and ``store compact`` and ``store check --repair`` hold it exclusive
(:func:`maintenance_lock`, which also refuses while a record says ``running`` and its run is not
dead): maintenance never moves a part from under a writer, and no writer starts while it runs.

On a shared file system ``flock`` is only as good as the file system makes it: NFSv4, GPFS and
Lustre mounted with ``-o flock`` lock across nodes; Lustre's ``localflock`` locks per node only;
where ``flock`` fails (Lustre's default ``noflock``), a run warns and goes on unlocked, and its
liveness is judged by host and pid instead. Shards of a SLURM array on different nodes use
different shard indices anyway, which is the documented way to split a job.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

from poutine_label.errors import StoreError
from poutine_label.store.diskio import NO_FLOCK_ERRNOS, write_atomic
from poutine_label.store.integrity import run_records
from poutine_label.store.layout import LOCKS, STORE_LOCK

GATE_NAME = "gate"
SHARD_GLOB = "shard-*of*.lock"
CRASHED_ERROR = "the process stopped without closing the run (killed?)"
# errno values of a file system without working flock (Lustre noflock: ENOSYS).
_NO_FLOCK = NO_FLOCK_ERRNOS


@dataclass(frozen=True)
class LockScope:
    """What one run writes: ``key`` names the folder, ``about`` says it in words (for messages)."""

    key: str
    about: dict[str, Any] = field(default_factory=dict)

    def describe(self) -> str:
        return ", ".join(f"{k} {v}" for k, v in self.about.items()) or self.key


def shard_lock_name(index: int, count: int) -> str:
    return f"shard-{index}of{count}.lock"


def _shard_count(path: Path) -> int | None:
    try:
        return int(path.name.removeprefix("shard-").removesuffix(".lock").split("of")[1])
    except (IndexError, ValueError):
        return None


def _try_lock(fh: BinaryIO, mode: int = fcntl.LOCK_EX) -> bool:
    """Non-blocking ``flock``: True when taken, False when another process holds it."""
    try:
        fcntl.flock(fh.fileno(), mode | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _read_holder(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8") or "{}")
    except (OSError, json.JSONDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def _holder_words(holder: dict[str, Any]) -> str:
    return (
        f"run {holder.get('run_id', '?')} (host {holder.get('host', '?')}, pid {holder.get('pid', '?')}, "
        f"shard {holder.get('shard', '?')})"
    )


@contextlib.contextmanager
def _gate(folder: Path) -> Iterator[None]:
    """The scope's short critical section (blocking: holders keep it for a few system calls)."""
    with open(folder / GATE_NAME, "a+b") as gate:
        fcntl.flock(gate.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(gate.fileno(), fcntl.LOCK_UN)


class RunLocks:
    """The locks of one run: take them with :func:`acquire_run_locks`, release with :meth:`release`."""

    def __init__(self, root: Path, handles: list[tuple[Path, BinaryIO]], supported: bool = True) -> None:
        self.root = root
        self._handles = handles
        self.supported = supported

    @property
    def paths(self) -> list[str]:
        """The lock files, relative to the store (the run record lists them)."""
        return [str(path.relative_to(self.root)) for path, _ in self._handles]

    def release(self) -> None:
        for _, fh in self._handles:
            with contextlib.suppress(OSError):
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
            fh.close()
        self._handles = []

    def __enter__(self) -> RunLocks:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _conflict(scope: LockScope, holder: dict[str, Any], index: int, count: int) -> StoreError:
    other = str(holder.get("shard", ""))
    if other and other.split("/")[-1] != str(count):
        return StoreError(
            f"{_holder_words(holder)} is writing the same frames ({scope.describe()}) into this store "
            f"with another shard count than {index}/{count}",
            hint=f"wait for it to finish; runs side by side must use one shard count (it runs {other})",
        )
    return StoreError(
        f"{_holder_words(holder)} is already writing the same frames ({scope.describe()}) into this store",
        hint="wait for it to finish, or split the work with --shard I/N (one index per run)",
    )


def _acquire_one(
    root: Path, scope: LockScope, index: int, count: int, holder: dict[str, Any]
) -> tuple[Path, BinaryIO]:
    folder = root / LOCKS / scope.key
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / shard_lock_name(index, count)
    with _gate(folder):
        fh = open(path, "a+b")  # noqa: SIM115 - held until RunLocks.release
        try:
            if not _try_lock(fh):
                raise _conflict(scope, _read_holder(path), index, count)
            for other in sorted(folder.glob(SHARD_GLOB)):
                if other == path or _shard_count(other) == count:
                    continue
                with open(other, "rb") as probe:
                    if not _try_lock(probe):
                        raise _conflict(scope, _read_holder(other), index, count)
                    fcntl.flock(probe.fileno(), fcntl.LOCK_UN)
            fh.seek(0)
            fh.truncate()
            fh.write((json.dumps({**holder, "scope": scope.about}, sort_keys=True) + "\n").encode())
            fh.flush()
        except BaseException:
            fh.close()  # closing drops a lock this process took
            raise
    return path, fh


def acquire_run_locks(
    root: str | os.PathLike[str],
    scopes: Iterable[LockScope],
    index: int,
    count: int,
    holder: dict[str, Any],
) -> RunLocks:
    """Take shard ``index``/``count`` of every scope, or raise :class:`StoreError` naming the run
    that holds one (what is already taken is released). ``holder`` (run id, host, pid, ...) is
    written into each lock file for that message. Never waits on another run."""
    root = Path(root)
    holder = {"host": socket.gethostname(), "pid": os.getpid(), "shard": f"{index}/{count}", **holder}
    taken: list[tuple[Path, BinaryIO]] = []
    try:
        for scope in sorted({s.key: s for s in scopes}.values(), key=lambda s: s.key):
            taken.append(_acquire_one(root, scope, index, count, holder))
    except OSError as exc:
        RunLocks(root, taken).release()
        if exc.errno not in _NO_FLOCK:
            raise StoreError(f"{root / LOCKS}: cannot take the run's lock ({exc})") from exc
        warnings.warn(
            f"{root}: the file system does not support flock ({exc.strerror}); "
            "runs of the same frames into this store are not kept apart",
            RuntimeWarning,
            stacklevel=2,
        )
        return RunLocks(root, [], supported=False)
    except BaseException:
        RunLocks(root, taken).release()
        raise
    return RunLocks(root, taken)


# ---------------------------------------------------------------------- dead runs
def pid_alive(pid: Any) -> bool:
    """Whether a process of this host with that id lives (another user's counts as alive)."""
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _lock_held_by(root: Path, rel: str, run_id: str) -> bool | None:
    """True when ``run_id`` holds the lock file ``rel``, False when nobody or another run does,
    None when it cannot tell (no flock, or a store this user may read but not lock)."""
    path = root / rel
    if not path.is_file():
        return False
    try:
        with _gate(path.parent), open(path, "rb") as probe:
            if _try_lock(probe, fcntl.LOCK_SH):
                fcntl.flock(probe.fileno(), fcntl.LOCK_UN)
                return False
            return _read_holder(path).get("run_id") == run_id
    except OSError:
        return None


def _is_dead(root: Path, record: dict[str, Any], this_host: str) -> bool:
    """A ``running`` record is dead when no live process holds its lock. Without lock files (a
    record written before locks existed, or a file system without flock) it is judged by host and
    pid: on this host, dead when its pid is gone; on another host, never (we cannot tell)."""
    locks = record.get("locks") or []
    verdicts = [_lock_held_by(root, rel, str(record.get("run_id"))) for rel in locks]
    known = [v for v in verdicts if v is not None]
    if known:
        return not any(known)
    return record.get("host") == this_host and not pid_alive(record.get("pid"))


def dead_runs(root: str | os.PathLike[str], *, host: str | None = None) -> list[str]:
    """Run ids whose record says ``running`` but whose process is gone (see :func:`_is_dead`).

    ``host`` keeps only the records written on that host: a run checks its own host's records at
    start (a lock probe across nodes is only right where the file system locks across nodes).
    """
    root = Path(root)
    this_host = socket.gethostname()
    return [
        str(record.get("run_id", path.stem))
        for path, record in run_records(root)  # a broken record is `store check`'s to report
        if record.get("status") == "running"
        and (host is None or record.get("host") == host)
        and _is_dead(root, record, this_host)
    ]


def mark_crashed(root: str | os.PathLike[str], run_ids: Iterable[str]) -> list[str]:
    """Set the records of ``run_ids`` that still say ``running`` to ``crashed`` (finished_at stays
    null: nobody saw the end; ``crash_noticed_at`` says when it was noticed). Returns those marked."""
    root = Path(root)
    wanted = set(run_ids)
    marked = []
    for path, record in run_records(root):
        run_id = str(record.get("run_id", path.stem))
        if run_id not in wanted or record.get("status") != "running":
            continue
        record.update(
            status="crashed",
            error=CRASHED_ERROR,
            crash_noticed_at=datetime.now(UTC).isoformat(timespec="seconds"),
        )
        text = json.dumps(record, indent=2, sort_keys=True, default=str) + "\n"
        write_atomic(root, path, text.encode("utf-8"), kept="the record still says running")
        marked.append(run_id)
    return marked


# ---------------------------------------------------------------------- the store lock
# ``locks/store.lock``: every StoreWriter holds it shared for its life; ``store compact`` and
# ``store check --repair`` hold it exclusive (and write who they are into it), so maintenance never
# rewrites or moves a part while a writer has one half written, and no writer starts meanwhile.
def _open_store_lock(root: Path) -> BinaryIO:
    (root / LOCKS).mkdir(parents=True, exist_ok=True)
    return open(root / STORE_LOCK, "a+b")


def _maintenance_words(root: Path) -> str:
    holder = _read_holder(root / STORE_LOCK)
    return (
        f"`store {holder.get('command', 'maintenance')}` (host {holder.get('host', '?')}, "
        f"pid {holder.get('pid', '?')})"
    )


def take_writer_lock(root: str | os.PathLike[str]) -> BinaryIO | None:
    """The shared store lock of a writer (None where the file system has no flock), or a
    :class:`StoreError` naming the maintenance that holds it exclusive."""
    root = Path(root)
    try:
        fh = _open_store_lock(root)
    except OSError as exc:
        if exc.errno in _NO_FLOCK:
            return None
        raise
    try:
        if not _try_lock(fh, fcntl.LOCK_SH):
            raise StoreError(
                f"{root}: {_maintenance_words(root)} is rewriting this store's parts",
                hint="wait for it to finish, then re-run the same command (a run resumes)",
            )
    except OSError as exc:
        fh.close()
        if exc.errno in _NO_FLOCK:
            return None
        raise
    except BaseException:
        fh.close()
        raise
    return fh


def release_lock(fh: BinaryIO | None) -> None:
    if fh is None:
        return
    with contextlib.suppress(OSError):
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
    fh.close()


def live_runs(root: str | os.PathLike[str]) -> list[str]:
    """Run ids whose record says ``running`` and whose process is not known to be gone."""
    root = Path(root)
    this_host = socket.gethostname()
    return [
        str(record.get("run_id", path.stem))
        for path, record in run_records(root)
        if record.get("status") == "running" and not _is_dead(root, record, this_host)
    ]


def _busy_message(root: Path, command: str, runs: list[str]) -> StoreError:
    if runs:
        first = _read_run_holder(root, runs[0])
        who = f"run {runs[0]}{first}" + (f" and {len(runs) - 1} more" if len(runs) > 1 else "")
        what = f"{who} is writing into this store"
    else:
        what = "a writer (`inspect audit`, or a run starting) holds this store's lock"
    return StoreError(
        f"{root}: {what}; `store {command}` does not run meanwhile",
        hint="wait for it to finish, or pass --wait (a run that died frees its lock at once: "
        "`store check` then lists it among the dead runs)",
    )


def _read_run_holder(root: Path, run_id: str) -> str:
    for _path, record in run_records(root):
        if record.get("run_id") == run_id:
            return f" (host {record.get('host', '?')}, pid {record.get('pid', '?')})"
    return ""


@contextlib.contextmanager
def maintenance_lock(
    root: str | os.PathLike[str], command: str, *, wait_s: float = 0.0, poll_s: float = 0.5
) -> Iterator[None]:
    """Hold the store lock exclusive for ``store <command>``: refused with a :class:`StoreError`
    naming the run while a run is alive or any writer holds the lock, unless it frees up within
    ``wait_s`` seconds. A record still ``running`` whose process is alive counts even where the
    file system has no flock (a run of an older version, or another node)."""
    root = Path(root)
    deadline = time.monotonic() + wait_s
    fh: BinaryIO | None = _open_store_lock(root)
    try:
        while True:
            runs = live_runs(root)
            locked = True
            if not runs and fh is not None:
                try:
                    locked = _try_lock(fh)
                except OSError as exc:
                    if exc.errno not in _NO_FLOCK:
                        raise
                    locked = True  # no flock here: the run records are all we can go by
            if locked and not runs:
                break
            if time.monotonic() >= deadline:
                raise _busy_message(root, command, runs)
            time.sleep(poll_s)
        if fh is not None:
            fh.seek(0)
            fh.truncate()
            holder = {"command": command, "host": socket.gethostname(), "pid": os.getpid()}
            fh.write((json.dumps(holder, sort_keys=True) + "\n").encode())
            fh.flush()
        yield
    finally:
        release_lock(fh)
