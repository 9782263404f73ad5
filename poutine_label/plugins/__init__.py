"""Plugin contracts (readers and engines) and their discovery through entry points.

Two entry-point groups: ``poutine_label.readers`` and ``poutine_label.engines``. The entry-point name
is the plugin's name (``wod-e2e``, ``vllm``); its object is a class implementing :class:`Reader` or
:class:`Engine`. poutine-label's own plugins are registered the same way in its ``pyproject.toml``.

Discovery is lazy and happens once per process: listing plugins imports nothing, loading one
imports only that module. Two entry points with the same name in one group are an error that names
both distributions; nothing is silently renamed or shadowed. The core names none of its plugins:
every installed distribution is considered (the CoVLA and WOD-E2E readers, ``poutine-label-covla``
and ``poutine-label-wod-e2e``, like anyone's) unless ``POUTINE_LABEL_PLUGINS`` (a comma list of
distribution names) restricts them; the core's own distribution is always considered. A reader that
is not installed is named in the core's metadata only: an extra of ``poutine-label`` named after the
reader (``poutine-label[covla]``) requires the distribution that provides it, which the error's hint
names (:func:`install_hint`).

A plugin declares its own options as a Pydantic model in the class variable ``Options``
(``poutine_label/plugins/options.py``); the core converts the user's ``--engine-opt`` and
``--reader-opt`` strings through it and refuses an unknown or malformed option with one line
naming the plugin and the option, and ``engines list --options`` / ``datasets list --options``
list them. An engine that declares nothing takes no options. A reader that declares nothing gets
its ``ReaderOptions.extra`` strings unchecked (the readers written before declared options parse
them themselves).
"""

from __future__ import annotations

import functools
import os
import re
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any, ClassVar, Generic, Literal, TypeVar, cast, get_args, get_origin

from poutine_label.errors import ConfigError, PluginError
from poutine_label.frames import Frame, FrameOrIssue, ImageSource, ReaderIssue, validate_frame
from poutine_label.images import DEFAULT_MAX_IMAGE_PIXELS, ImagePolicy
from poutine_label.plugins.generation import GenerationRequest as GenerationRequest
from poutine_label.plugins.generation import GenerationResult as GenerationResult
from poutine_label.plugins.generation import SamplingParams as SamplingParams
from poutine_label.plugins.options import NoOptions, PluginOptions, parse_plugin_options
from poutine_label.plugins.options import OptionError as OptionError
from poutine_label.plugins.streaming import AsyncEngine as AsyncEngine
from poutine_label.plugins.streaming import AsyncStream as AsyncStream
from poutine_label.plugins.streaming import ChunkedStream, EngineStream

READERS_GROUP = "poutine_label.readers"
ENGINES_GROUP = "poutine_label.engines"
OWN_DISTRIBUTION = "poutine-label"
# A plugin's options model: ``Reader[CovlaOptions]`` makes ``self.settings`` a ``CovlaOptions``.
OptionsT = TypeVar("OptionsT", bound=PluginOptions)


def _declare_options(cls: type, base: type) -> None:
    """``Options`` of a plugin class from its generic argument (``class R(Reader[MyOptions])``).

    The argument types ``settings`` (readers) or ``options`` (engines) for type checkers, and
    ``Options`` is what the core converts the user's strings through at run time: a class that names
    both must name one model (or a subclass of it), else it is a ``TypeError`` at definition.
    """
    for generic in cls.__dict__.get("__orig_bases__", ()):
        origin = get_origin(generic)
        if not (isinstance(origin, type) and issubclass(origin, base)):
            continue
        (argument,) = get_args(generic)
        if not (isinstance(argument, type) and issubclass(argument, PluginOptions)):
            return  # still generic (a TypeVar): a subclass names the model
        declared = cls.__dict__.get("Options")
        if declared is None:
            setattr(cls, "Options", argument)  # noqa: B010 - a ClassVar of the base, set on the subclass
        elif not (isinstance(declared, type) and issubclass(declared, argument)):
            raise TypeError(f"{cls.__qualname__}.Options is {declared!r}, its base says {argument.__name__}")
        return


# --------------------------------------------------------------------------------------------- readers
FramePurpose = Literal["annotation", "training"]


@dataclass
class ReaderOptions:
    """Options every reader understands; ``extra`` carries reader-specific ones (``--reader-opt k=v``),
    as given (strings from the CLI): the reader converts them through its ``Options`` model.

    ``purpose`` says which frames are wanted. ``annotation`` (``run``): the labeller's frames every
    ``stride_s``, each with its whole image window (WOD-E2E: 8 cameras at t = -1.0, -0.5, 0 s).
    ``training`` (``export sft``): every frame every ``stride_s`` that has what a *trainer* sees
    (WOD-E2E: the three front cameras at t = 0; CoVLA: the front camera at t = -1.0, -0.5, 0 s),
    with the same keys as annotation frames, so a caption finds its frame. A reader without a
    distinct training set of views may treat both alike.
    """

    stride_s: float = 1.0
    image_policy: ImagePolicy | None = None  # None: views decode at native size
    cache_dir: Path | None = None
    extra: dict[str, str] = field(default_factory=dict)
    purpose: FramePurpose = "annotation"
    # images over this many pixels are refused, not decoded (``--max-image-pixels``)
    max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS

    def to_json(self) -> dict[str, Any]:
        """What a run record keeps (``config.reader_options``): the reader's own options flat,
        beside ``stride_s`` and ``max_image_pixels``."""
        return {"stride_s": self.stride_s, "max_image_pixels": self.max_image_pixels, **self.extra}

    @classmethod
    def from_json(cls, data: dict[str, Any] | None) -> ReaderOptions:
        """The options of a run record (records older than ``max_image_pixels`` lack it)."""
        data = dict(data or {})
        stride = float(data.pop("stride_s", 1.0) or 1.0)
        pixels = int(data.pop("max_image_pixels", DEFAULT_MAX_IMAGE_PIXELS) or DEFAULT_MAX_IMAGE_PIXELS)
        extra = {str(k): str(v) for k, v in data.items() if v is not None}
        return cls(stride_s=stride, max_image_pixels=pixels, extra=extra)


class Reader(ABC, Generic[OptionsT]):
    """Reads one dataset format and yields annotation frames.

    ``iter_frames`` yields :class:`~poutine_label.frames.Frame` objects, in a deterministic order,
    and a :class:`~poutine_label.frames.ReaderIssue` for each piece of bad input (naming the file,
    record and reason) instead of raising; the caller skips it, or stops under ``--strict``.

    The reader's own options (``--reader-opt``) are a
    :class:`~poutine_label.plugins.options.PluginOptions` model named as the generic argument
    (``class MyReader(Reader[MyOptions])``, which sets ``Options``) or in ``Options``; converted
    from ``options.extra`` on construction and kept, typed, as ``self.settings``. A reader that
    declares none takes none (``NoOptions``): an unknown option is refused with one line naming
    the reader, as for engines. ``poutine_label.plugins.toolkit`` holds what readers share (the
    time grids, poses, the intent rule, stride and partition helpers).

    The reader's pixel limit is ``self.max_image_pixels`` (``ReaderOptions.max_image_pixels``):
    pass it to ``images.open_image(..., max_pixels=...)``, to the image sources that decode
    (``FileImage(..., max_pixels=...)``) and to each ``Frame(max_image_pixels=...)``; nothing in
    the process holds a limit, so two readers with different ones each keep theirs. A frame that
    comes out of ``iter_frames`` with another limit than its reader's is checked again against the
    reader's (and becomes a ``ReaderIssue`` if a view is over it), so a reader that forgets to pass
    it still keeps the user's limit.
    """

    dataset_id: ClassVar[str]
    Options: ClassVar[type[PluginOptions]] = NoOptions
    description: ClassVar[str] = ""
    # Facts about the dataset that the paper's recipe needs (the defaults suit a frames-jsonl-like
    # dataset whose frames are given one by one):
    # the recording's frame period; ``export sft`` draws its pool at this stride (None: ``stride_s``).
    native_stride_s: ClassVar[float | None] = None
    # the splits ``run`` captions when no --split is given (None: every split present).
    annotation_splits: ClassVar[tuple[str, ...] | None] = None
    # the share of the training pool ``export sft`` selects by default (the paper: 0.2 WOD-E2E, 0.1 CoVLA).
    sft_fraction: ClassVar[float] = 1.0
    # prompt variants the reader ships, for frames whose ``prompt_variant`` the prompt folder lacks:
    # {prompt name ("annotation", "sft"): {variant: {template variable: text}}}. The annotation
    # prompt's variables are ``scenario_kind`` and ``image_kind``, the SFT prompts' ``image_input``
    # (``prompts/*/prompt.toml``); a shipped variant is hashed into caption ids like any other.
    prompt_variants: ClassVar[Mapping[str, Mapping[str, Mapping[str, str]]]] = {}
    # whether frames may carry rated trajectories (``Frame.preference``: WOD-E2E's val); ``score``
    # without ``--dataset`` scores on the only installed reader that says so.
    rated_trajectories: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _declare_options(cls, Reader)
        if "iter_frames" in cls.__dict__:
            setattr(cls, "iter_frames", _at_the_readers_limit(cls.__dict__["iter_frames"]))  # noqa: B010

    def __init__(self, root: Path, options: ReaderOptions | None = None) -> None:
        self.root = Path(root)
        self.options = options or ReaderOptions()
        self.settings: OptionsT = self.parse_options(self.options.extra)

    @property
    def max_image_pixels(self) -> int:
        """The most pixels one image of this reader may have (``--max-image-pixels``)."""
        return self.options.max_image_pixels

    @classmethod
    def parse_options(cls: type[Reader[OptionsT]], raw: dict[str, Any] | None) -> OptionsT:
        """``raw`` (``--reader-opt`` strings or values) as this reader's ``Options``; a bad one is a
        :class:`~poutine_label.errors.ConfigError` naming the reader."""
        parsed = parse_plugin_options("reader", registered_name(READERS_GROUP, cls), cls.Options, raw)
        return cast(OptionsT, parsed)  # ``Options`` is the generic argument (``_declare_options``)

    @abstractmethod
    def splits(self) -> list[str]:
        """Splits present under ``root``."""

    @abstractmethod
    def iter_frames(
        self, split: str | None = None, scenarios: Sequence[str] | None = None
    ) -> Iterator[FrameOrIssue]:
        """Annotation frames of one split (all splits when ``None``), and the issues met reading them.

        ``scenarios`` partitions the work (feeder workers, Ray partitions), like a datasets
        builder's split generators: given a list from :meth:`scenarios`, only those scenarios are
        read (the others are skipped unread) and only their issues are yielded; given ``()``, only
        the issues of the split that belong to no scenario (an unreadable shard or side file, an
        empty dataset). A reader whose :meth:`scenarios` returns ``None`` is never passed one.
        """

    def scenarios(self, split: str | None = None) -> list[str] | None:
        """The scenario ids of ``split`` in reading order, listed without reading frames (from file
        names or an index), or ``None`` (the default) when the reader cannot list them cheaply:
        each feeder worker then reads the split whole and keeps its own scenarios' frames."""
        return None

    def default_annotation_splits(self, split: str | None = None) -> list[str | None]:
        """The splits ``run`` walks: ``[split]`` when given, else the ``annotation_splits`` that are
        present, else every split (``[None]``)."""
        if split:
            return [split]
        if self.annotation_splits is None:
            return [None]
        present = self.splits()
        chosen: list[str | None] = [s for s in self.annotation_splits if s in present]
        return chosen or [None]

    def count_frames(self, split: str | None = None) -> int | None:
        """How many frames ``iter_frames(split)`` will yield, if known cheaply (for the ETA)."""
        return None

    def resolve_image(self, ref: str) -> ImageSource:
        """Re-open an image by the ``ref`` its view carried (used by the report)."""
        raise NotImplementedError(f"{type(self).__name__} cannot resolve image refs")

    @classmethod
    def write_sample(cls, directory: Path) -> Path | None:
        """Write a small synthetic dataset in this reader's on-disk format under ``directory`` and
        return the ``--root`` to read it from (``poutine-label demo`` writes one per installed
        reader), or None (the default) when the reader ships no generator."""
        return None


def _at_the_readers_limit(
    iter_frames: Callable[..., Iterator[FrameOrIssue]],
) -> Callable[..., Iterator[FrameOrIssue]]:
    """``iter_frames`` whose frames all carry their reader's pixel limit (see :class:`Reader`)."""

    @functools.wraps(iter_frames)
    def frames(self: Reader[Any], *args: Any, **kwargs: Any) -> Iterator[FrameOrIssue]:
        limit = self.max_image_pixels
        for item in iter_frames(self, *args, **kwargs):
            if isinstance(item, Frame) and item.max_image_pixels != limit:
                try:
                    validate_frame(item, limit)
                except ValueError as exc:
                    yield ReaderIssue(*item.where(), str(exc), key=str(item.key))
                    continue
                item.max_image_pixels = limit
            yield item

    return frames


# --------------------------------------------------------------------------------------------- engines
@dataclass
class EngineConfig:
    """The model and the engine's options as the user gave them (``--engine-opt`` strings or Python
    values; the run record keeps them so); the engine converts them through its ``Options``."""

    model: str
    options: dict[str, Any] = field(default_factory=dict)


DEFAULT_IN_FLIGHT = 8


class Engine(ABC, Generic[OptionsT]):
    """Answers rendered chat requests. Validation, retries and failure records live in the core.

    The run drives an engine through a stream (``streaming.py``): it submits each request when
    it is prepared, keeps up to ``max_in_flight`` in flight (``run --max-in-flight``, else
    :meth:`default_in_flight`) and collects each result when it is finished. An engine implements one of two shapes:

    * ``generate(chunk)`` only (the original contract, still complete): the core's
      :class:`~poutine_label.plugins.streaming.ChunkedStream` answers up to ``max_in_flight``
      requests per call;
    * :class:`~poutine_label.plugins.streaming.AsyncEngine`'s ``async agenerate(request)``: every
      request in flight runs concurrently and returns when it is done (vLLM, HTTP endpoints).

    The engine's options (``--engine-opt``) are a
    :class:`~poutine_label.plugins.options.PluginOptions` model named as the generic argument
    (``class MyEngine(Engine[MyOptions])``, which sets ``Options``) or in ``Options``, converted
    from ``config.options`` on construction and kept, typed, as ``self.options``. The default
    takes none.
    """

    description: ClassVar[str] = ""
    Options: ClassVar[type[PluginOptions]] = NoOptions

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _declare_options(cls, Engine)

    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self.options: OptionsT = self.parse_options(config.options)

    @classmethod
    def parse_options(cls: type[Engine[OptionsT]], raw: Mapping[str, Any] | None) -> OptionsT:
        """``raw`` (``--engine-opt`` strings or values) as this engine's ``Options``; a bad one is a
        :class:`~poutine_label.errors.ConfigError` naming the engine (needs no engine built)."""
        parsed = parse_plugin_options("engine", registered_name(ENGINES_GROUP, cls), cls.Options, raw)
        return cast(OptionsT, parsed)  # ``Options`` is the generic argument (``_declare_options``)

    @abstractmethod
    def generate(self, requests: Sequence[GenerationRequest]) -> list[GenerationResult]:
        """Answer a chunk of requests; results in the same order as the requests."""

    def default_in_flight(self) -> int:
        """Requests worth keeping in flight when the user does not say (``run --max-in-flight``):
        a streaming engine, enough to keep its scheduler full; a chunk engine, its batch."""
        return DEFAULT_IN_FLIGHT

    def stream(self, max_in_flight: int) -> EngineStream:
        """A stream for one run; a chunk engine answers ``max_in_flight`` requests per call."""
        return ChunkedStream(self, max_in_flight)

    def info(self) -> dict[str, Any]:
        """Provenance: model, revision, package versions."""
        return {"model": self.config.model}

    def close(self) -> None:
        """Free the model; called once at the end of a run."""


# --------------------------------------------------------------------------------------------- registry
@dataclass(frozen=True)
class PluginInfo:
    group: str
    name: str
    value: str
    distribution: str
    version: str

    @property
    def builtin(self) -> bool:
        """Shipped inside the core distribution itself (``frames-jsonl``, the engines)."""
        return _normalised(self.distribution) == OWN_DISTRIBUTION

    def load(self) -> Any:
        try:
            return metadata.EntryPoint(self.name, self.value, self.group).load()
        except Exception as exc:  # an import error in a plugin must not look like ours
            raise PluginError(
                f"plugin {self.name!r} ({self.value}) from {self.distribution} {self.version} failed to load: {exc}",
                hint=f"reinstall {self.distribution}, or set POUTINE_LABEL_PLUGINS to skip it",
            ) from exc


def _normalised(dist: str) -> str:
    """A distribution name as PEP 503 compares them (``Poutine_Label.covla`` is ``poutine-label-covla``)."""
    return re.sub(r"[-_.]+", "-", dist).lower().strip()


def _allowed(dist: str) -> bool:
    """The core itself, and every other distribution unless ``POUTINE_LABEL_PLUGINS`` lists others."""
    allow = os.environ.get("POUTINE_LABEL_PLUGINS")
    if not allow or _normalised(dist) == OWN_DISTRIBUTION:
        return True
    return _normalised(dist) in {_normalised(d) for d in allow.split(",") if d.strip()}


_EXTRA_MARKER = re.compile(r"""extra\s*==\s*['"]([^'"]+)['"]""")


def install_hint(group: str, name: str) -> str | None:
    """What to install for reader ``name`` that is not installed, from the core's own metadata: the
    extra named after it (``poutine-label[covla]``) whose one requirement is a reader distribution
    (``poutine-label-<...>``, the plugins' naming); None for an engine, or when no extra says so (the
    runtime extras, ``transformers`` or ``ray``, name no reader)."""
    if group != READERS_GROUP:
        return None
    try:
        requires = metadata.metadata(OWN_DISTRIBUTION).get_all("Requires-Dist") or []
    except metadata.PackageNotFoundError:
        return None
    wanted: list[str] = []
    for requirement in requires:
        spec, _, marker = requirement.partition(";")
        extra = _EXTRA_MARKER.search(marker)
        if extra and _normalised(extra.group(1)) == _normalised(name):
            wanted.append(re.split(r"[\s<>=!~\[(@]", spec.strip(), maxsplit=1)[0])
    if len(wanted) != 1 or not _normalised(wanted[0]).startswith(OWN_DISTRIBUTION + "-"):
        return None
    return f"pip install {wanted[0]} (or 'poutine-label[{name}]')"


def discover(group: str) -> dict[str, PluginInfo]:
    """Every plugin of ``group`` by name; duplicate names raise :class:`PluginError`."""
    found: dict[str, PluginInfo] = {}
    seen: set[str] = set()
    for dist in metadata.distributions():
        dist_name = dist.metadata["Name"] or "?"
        # The same distribution can be visible twice on sys.path; the first one is what imports.
        normalised = _normalised(dist_name)
        if normalised in seen or not _allowed(dist_name):
            continue
        seen.add(normalised)
        for ep in dist.entry_points:
            if ep.group != group:
                continue
            info = PluginInfo(group, ep.name, ep.value, dist_name, dist.version)
            previous = found.get(ep.name)
            if previous is not None and previous != info:
                raise PluginError(
                    f"two {group} plugins are named {ep.name!r}: {previous.value} from "
                    f"{previous.distribution} {previous.version}, and {info.value} from {dist_name} {dist.version}",
                    hint="uninstall one of the two distributions",
                )
            found[ep.name] = info
    return dict(sorted(found.items()))


@cache
def _cached(group: str) -> dict[str, PluginInfo]:
    return discover(group)


def plugins(group: str, *, refresh: bool = False) -> dict[str, PluginInfo]:
    if refresh:
        _cached.cache_clear()
    return _cached(group)


def _get(group: str, name: str, base: type, kind: str) -> type:
    available = plugins(group)
    if name not in available:
        listed = f"available: {', '.join(available) or 'none'} (poutine-label {kind}s list)"
        install = install_hint(group, name)
        raise PluginError(
            f"no {kind} named {name!r}" + (" is installed" if install else ""),
            hint=f"{install}; {listed}" if install else listed,
        )
    obj = available[name].load()
    if not (isinstance(obj, type) and issubclass(obj, base)):
        raise PluginError(
            f"{kind} plugin {name!r} ({available[name].value}) is not a {base.__name__} subclass"
        )
    return obj


def registered_name(group: str, cls: type) -> str:
    """The entry-point name ``cls`` is registered under in ``group`` (for messages), else its class name."""
    try:
        found = plugins(group)
    except PluginError:
        return cls.__name__
    for info in found.values():
        module, _, attr = (part.strip() for part in info.value.partition(":"))
        if attr == cls.__qualname__ and (cls.__module__ == module or cls.__module__.startswith(module + ".")):
            return info.name
    return cls.__name__


def get_reader(name: str) -> type[Reader]:
    return _get(READERS_GROUP, name, Reader, "dataset")


def get_engine(name: str) -> type[Engine]:
    return _get(ENGINES_GROUP, name, Engine, "engine")


def open_reader(name: str, root: Path, options: ReaderOptions | None = None) -> Reader:
    """The reader ``name`` over ``root``: an unknown dataset, or a root that does not exist, is
    one line before anything heavier (a store, a model) is touched."""
    cls = get_reader(name)
    if not Path(root).exists():
        raise ConfigError(
            f"--root {root}: no such folder", hint=f"give the folder of the {name} dataset as downloaded"
        )
    return cls(Path(root), options or ReaderOptions())


def iter_plugins(group: str) -> Iterator[PluginInfo]:
    yield from plugins(group).values()
