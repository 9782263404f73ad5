"""Helpers shared by the built-in engines: installed versions, the checkpoint's revision, dtype names."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path
from typing import Any

from poutine_label.hashing import bytes_hash
from poutine_label.plugins.options import lower

# The usual short names of the dtypes (``dtype=bf16``).
DTYPE_ALIASES = {"bf16": "bfloat16", "fp16": "float16", "half": "float16", "fp32": "float32"}


def dtype_name(value: Any) -> Any:
    """A before-validator for a ``dtype`` option: ``BF16`` is ``bfloat16``."""
    value = lower(value)
    return DTYPE_ALIASES.get(value, value) if isinstance(value, str) else value


def package_version(package: str) -> str | None:
    """The installed version of a distribution, or None when it is not installed."""
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def model_revision(model: str, revision: str | None = None, commit: str | None = None) -> str:
    """What identifies the weights a run used, for its provenance.

    ``commit`` when the loader already knows it; for a local folder, a content hash of its
    ``config.json``; for a hub id, the resolved commit of the locally cached ``config.json`` (else
    that file's hash); else the ``revision`` asked for, else ``"unknown"``. Never downloads.
    """
    if commit:
        return str(commit)
    local = Path(model)
    config_path: Path | None = None
    if local.is_dir():
        config_path = local / "config.json"
    else:
        try:
            from transformers.utils.hub import cached_file, extract_commit_hash

            found = cached_file(model, "config.json", revision=revision)
            resolved = extract_commit_hash(found, None) if found else None
            if resolved:
                return str(resolved)
            config_path = Path(found) if found else None
        except Exception:
            config_path = None
    if config_path is not None and config_path.is_file():
        return bytes_hash(config_path.read_bytes())
    return revision or "unknown"
