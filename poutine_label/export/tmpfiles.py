"""An export's temporary files: each file is complete or absent, and a killed export's leftovers go.

Every file an export writes (records, images, the trainer's extra files, ``export.json``) is
first written to ``.<name>.<host>.<pid>.tmp`` beside it and renamed into place once complete; on
an exception the temporary is removed. A process killed outright (SIGKILL, the OOM killer, a
lost node) cannot remove its own, so an export first removes, from its output folder and its
``images/`` folders, the temporaries that this host's processes left and that are no longer
alive. A temporary of a live process, or of another host (the folder on a shared filesystem),
is left alone: that export may still be writing it.

A full or read-only disk (:data:`OUTPUT_ERRNOS`) is a problem of the folder written to, never of
the frame being exported: it ends the export (a frame whose image does not decode is skipped).
"""

from __future__ import annotations

import errno
import os
import re
import socket
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from poutine_label.store.diskio import DISK_FULL_ERRNOS
from poutine_label.store.locks import pid_alive

TMP_SUFFIX = ".tmp"
IMAGES_DIR = "images"
# the host in a file name: letters, digits and dashes only, so the name parses back
HOST = re.sub(r"[^A-Za-z0-9-]+", "-", socket.gethostname()).strip("-") or "host"
_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.(?P<host>[A-Za-z0-9-]+)\.(?P<pid>[0-9]+)\.tmp$")
OUTPUT_ERRNOS = DISK_FULL_ERRNOS | {errno.EROFS}


def is_output_error(exc: BaseException) -> bool:
    """A full disk or quota, or a read-only filesystem: the export cannot go on."""
    return isinstance(exc, OSError) and exc.errno in OUTPUT_ERRNOS


@contextmanager
def naming(path: Path) -> Iterator[None]:
    """An OSError raised without a file name (``write()`` on a full disk) names ``path``."""
    try:
        yield
    except OSError as exc:
        if exc.filename is None and exc.errno is not None:
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
        raise


def temporary_for(path: Path) -> Path:
    """Where ``path`` is written before it is renamed into place: ``.<name>.<host>.<pid>.tmp``."""
    return path.with_name(f".{path.name}.{HOST}.{os.getpid()}{TMP_SUFFIX}")


def write_atomic(path: Path, write: Callable[[Path], object]) -> Path:
    """``write(temporary)``, then rename it to ``path``; on any exception the temporary is removed."""
    tmp = temporary_for(path)
    try:
        with naming(path):
            write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def stale_temporaries(out_dir: Path) -> list[Path]:
    """The temporaries in ``out_dir`` and its ``images/*/`` folders left by dead processes of this host."""
    out_dir = Path(out_dir)
    images = out_dir / IMAGES_DIR
    folders = [out_dir, *(sorted(p for p in images.iterdir() if p.is_dir()) if images.is_dir() else [])]
    stale = []
    for folder in folders:
        if not folder.is_dir():
            continue
        with os.scandir(folder) as entries:
            for entry in entries:
                found = _TEMPORARY.match(entry.name)
                if (
                    found
                    and found["host"] == HOST
                    and entry.is_file(follow_symlinks=False)
                    and not pid_alive(int(found["pid"]))
                ):
                    stale.append(Path(entry.path))
    return sorted(stale)


def remove_stale_temporaries(out_dir: Path) -> list[str]:
    """Remove :func:`stale_temporaries`; returns their paths relative to ``out_dir``."""
    removed = []
    for path in stale_temporaries(out_dir):
        path.unlink(missing_ok=True)
        removed.append(path.relative_to(out_dir).as_posix())
    return removed
