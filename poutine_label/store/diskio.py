"""Writing the store's own files: complete or not at all, and a full disk as one clear error.

Every file the store writes (parts, run records, the format file, compaction journals) is written
under a temporary name, fsynced and renamed into place (:func:`write_atomic`; a streaming writer
uses :func:`guarded_write` around its own writes). When a write fails, the temporary is removed:
a full disk leaves no partial file behind. ``ENOSPC`` and ``EDQUOT`` become a
:class:`StoreError` naming the file, the store and what to free (:func:`disk_full_error`); other
``OSError`` s are raised as they are.
"""

from __future__ import annotations

import contextlib
import errno
import os
import uuid
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import BinaryIO

from poutine_label.errors import StoreError
from poutine_label.store.layout import QUARANTINE

DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
# what flock raises on a file system mounted without it (Lustre without -o flock, some NFS)
NO_FLOCK_ERRNOS = frozenset({errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOLCK, errno.EINVAL})


def fsync_dir(path: Path) -> None:
    """Make a rename or unlink in ``path`` durable (best effort: not every file system allows it)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS


def disk_full_error(root: Path, path: Path, kept: str) -> StoreError:
    """The one line for a full disk (or quota): the file, the store, and what was kept."""
    return StoreError(
        f"disk full writing {path}: free space on the file system holding {root} ({kept})",
        hint=f"free space or raise the quota on the file system of {root} (`df -h {root}`), then re-run "
        "the same command",
    )


@contextlib.contextmanager
def guarded_write(root: Path, path: Path, temporaries: list[Path], kept: str) -> Iterator[None]:
    """On an ``OSError`` inside, remove ``temporaries``; a full disk becomes :func:`disk_full_error`."""
    try:
        yield
    except OSError as exc:
        for tmp in temporaries:
            with contextlib.suppress(OSError):
                tmp.unlink()
        if is_disk_full(exc):
            raise disk_full_error(root, path, kept) from exc
        raise


def write_atomic(
    root: Path,
    path: Path,
    write: Callable[[BinaryIO], object] | bytes,
    *,
    kept: str,
    tmp: Path | None = None,
) -> None:
    """Write ``path`` (bytes, or a function writing to an open binary file) via a fsynced temporary.

    ``kept`` says what survives a full disk (it ends the error message). ``tmp`` defaults to
    ``<name>.<pid>.tmp`` next to ``path`` (two processes never share one).
    """
    tmp = tmp or path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with guarded_write(root, path, [tmp], kept):
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            if isinstance(write, bytes):
                fh.write(write)
            else:
                write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    fsync_dir(path.parent)


def quarantine_stamp() -> str:
    """The name of one repair's quarantine folder (``quarantine/<time>-<random>/``)."""
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ") + "-" + uuid.uuid4().hex[:6]


class Quarantine:
    """``STORE/quarantine/<time>/``: where repairs move what they take out, under its relative path.

    Nothing a repair takes out is deleted. The folder is made on the first move.
    """

    def __init__(self, root: Path, stamp: str) -> None:
        self.root = root
        self.folder = root / QUARANTINE / stamp
        self.moved: list[str] = []

    def move(self, path: Path) -> str:
        """Move ``path`` (a file, or a link itself, never what it points to) into the quarantine."""
        rel = path.relative_to(self.root)
        (self.folder / rel).parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, self.folder / rel)
        self.moved.append(str(rel))
        return str(rel)

    @property
    def used(self) -> str | None:
        """The quarantine folder relative to the store, once something was moved there."""
        return str(self.folder.relative_to(self.root)) if self.moved else None
