"""Helpers shared by the built-in engines: installed versions, the checkpoint's revision, dtype names,
and whether a model can be loaded from here.

A ``--model`` that names a folder that exists is a path: whatever fails in it is that folder's
problem. Anything else is a hub id, looked up in the hub cache (``HF_HOME``) and, unless
``HF_HUB_OFFLINE=1``, on the hub. A model that is not there (no such folder, not cached, the hub
offline or unreachable, no such repository or revision, a gated one) is one
:class:`~poutine_label.errors.ModelUnavailableError` naming the model, where it was looked for and
the next step, whichever loader (transformers, vLLM, a tokenizer) found out.
"""

from __future__ import annotations

from importlib import metadata
from pathlib import Path
from typing import Any

from poutine_label.errors import ModelUnavailableError, exception_chain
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


def hub_cache() -> str:
    """The hub cache this process reads (``HF_HUB_CACHE``, else ``HF_HOME/hub``)."""
    from huggingface_hub import constants

    return str(constants.HF_HUB_CACHE)


def _not_cached(model: str, at: str, revision: str | None) -> ModelUnavailableError:
    from huggingface_hub import constants

    why = (
        "HF_HUB_OFFLINE=1: the hub is not asked" if constants.is_offline_mode() else "the hub was not reached"
    )
    download = f"hf download {model}" + (f" --revision {revision}" if revision else "")
    return ModelUnavailableError(
        f"model {at} is not a local folder, and its files are not in the hub cache {hub_cache()} ({why})",
        hint=f"pass a local checkpoint folder, set HF_HOME to the cache that holds it, "
        f"or download it first where the hub is reachable: `{download}`",
    )


# transformers' own words when it wraps a hub error in a plain OSError without chaining it
_NOT_THERE_WORDS = ("couldn't connect to", "is not a local folder and is not a valid model identifier")


def model_unavailable(
    model: str, exc: BaseException, revision: str | None = None
) -> ModelUnavailableError | None:
    """The error to raise when loading ``model`` failed with ``exc`` because the model is not
    there (see the module docstring); None when it failed for another reason."""
    if Path(model).expanduser().is_dir():
        return None
    try:
        from huggingface_hub import errors as hub
    except ImportError:
        return None
    at = f"{model!r}" + (f" (revision {revision})" if revision else "")
    for cause in exception_chain(exc):
        if isinstance(cause, hub.HFValidationError):
            return ModelUnavailableError(
                f"model {model!r}: no such folder, and not a hub id (ORG/NAME)",
                hint="pass a checkpoint folder that exists, or a hub id such as Qwen/Qwen2.5-VL-72B-Instruct",
            )
        if isinstance(cause, hub.GatedRepoError):
            return ModelUnavailableError(
                f"model {at} is gated on the hub: this account may not download it",
                hint=f"accept its terms at https://huggingface.co/{model}, then `hf auth login` (or set HF_TOKEN)",
            )
        if isinstance(cause, hub.RevisionNotFoundError):
            return ModelUnavailableError(
                f"model {at}: the hub has no such revision",
                hint="check --model-revision (a branch, tag or commit of the repository)",
            )
        if isinstance(cause, hub.RepositoryNotFoundError):
            return ModelUnavailableError(
                f"model {at} is not a local folder and not a model on the hub (or a private one)",
                hint="check the folder or hub id; for a private model, `hf auth login` (or set HF_TOKEN)",
            )
        if isinstance(cause, hub.OfflineModeIsEnabled | hub.LocalEntryNotFoundError):
            return _not_cached(model, at, revision)
    if any(words in str(exc) for words in _NOT_THERE_WORDS):
        return _not_cached(model, at, revision)
    return None


def require_model(model: str, revision: str | None = None) -> None:
    """Raise :func:`model_unavailable`'s error unless ``model`` is a folder or a hub model whose
    ``config.json`` is cached or, online, can be fetched: one small file, before any loader asks
    for a dozen (each retried for tens of seconds when the hub is unreachable). Other failures are
    left to the loader, which names them better."""
    path = Path(model).expanduser()
    if path.is_dir():
        return
    if path.exists():
        raise ModelUnavailableError(
            f"model {model!r} is a file, not a checkpoint folder",
            hint="pass the folder that holds config.json and the weights, or a hub id",
        )
    try:
        from huggingface_hub import hf_hub_download
    except ImportError:  # the loader's own import error names the missing extra
        return
    try:
        hf_hub_download(model, "config.json", revision=revision)
    except Exception as exc:
        unavailable = model_unavailable(model, exc, revision)
        if unavailable is not None:
            raise unavailable from exc
