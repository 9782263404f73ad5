"""Where a CoVLA release keeps each scene's files: the Full and the Mini layouts.

Full release (``turing-motors/CoVLA-Dataset``, tarballs extracted in place)::

    ROOT/videos/<id>.mp4            one 20 Hz clip per scene, id = 16 hex characters
    ROOT/states/<id>.jsonl          {"<frame>": {flat state record}} per line
    ROOT/captions/<id>.jsonl        {"<frame>": {caption record}} per line (optional here)
    ROOT/front_car/, traffic_lights/, metadata.jsonl   not read by this plugin

Mini release (``turing-motors/CoVLA-Dataset-Mini``)::

    ROOT/metadata.json              {"image_size": [1928, 1208], "frequency": 20}
    ROOT/index.csv                  not needed: scenes are found from the files
    ROOT/states/<scene>.jsonl       records with frame_id, image_path and a nested ego_state
    ROOT/captions/<scene>.jsonl     records concatenated without newlines
    ROOT/images/<scene>/0000.png    extracted frames, or ROOT/images/<scene>.tar.gz holding them
    ROOT/video_samples/<scene>.mp4  the clip as video

A scene is every stem found under ``states/`` or among the media (videos, image folders, image
archives, video samples), so a scene missing one of its files is reported instead of silently
dropped. Mini frames come from, in this order: extracted PNGs, the image archive, the video sample
(``--reader-opt mini_source=png|tar|video`` forces one).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

FULL = "full"
MINI = "mini"
NATIVE_SIZE = (1928, 1208)  # the comma-three road camera; matches K's principal point (964, 604)
_TAR_SUFFIX = ".tar.gz"
_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")


@dataclass(frozen=True)
class Scene:
    """One clip: its id (the file stem) and the files that hold it (``None`` where absent)."""

    stem: str
    states: Path
    captions: Path | None
    video: Path | None = None
    image_dir: Path | None = None
    image_tar: Path | None = None

    @property
    def scenario_id(self) -> str:
        """The stem, made safe for a frame key (Mini route names already are)."""
        return _UNSAFE.sub("_", self.stem)

    @property
    def source_kind(self) -> str | None:
        if self.image_dir is not None:
            return "png"
        if self.image_tar is not None:
            return "tar"
        if self.video is not None:
            return "video"
        return None


@dataclass(frozen=True)
class Layout:
    kind: str  # FULL | MINI
    root: Path
    scenes: tuple[Scene, ...]
    native_size: tuple[int, int] = NATIVE_SIZE


def detect(root: Path, forced: str | None = None) -> str:
    """``full`` when ``videos/`` is there, ``mini`` for Mini's files; ``forced`` overrides."""
    if forced:
        if forced not in (FULL, MINI):
            raise ValueError(f"layout must be 'full' or 'mini', got {forced!r}")
        return forced
    if (root / "videos").is_dir():
        return FULL
    if any((root / name).exists() for name in ("metadata.json", "index.csv", "images", "video_samples")):
        return MINI
    raise FileNotFoundError(
        f"{root} holds neither videos/ (CoVLA full release) nor metadata.json, images/ or video_samples/ (Mini)"
    )


def _stems(folder: Path, suffix: str) -> dict[str, Path]:
    if not folder.is_dir():
        return {}
    return {p.name[: -len(suffix)]: p for p in folder.iterdir() if p.is_file() and p.name.endswith(suffix)}


def _mini_size(root: Path) -> tuple[int, int]:
    meta = root / "metadata.json"
    if meta.is_file():
        size = json.loads(meta.read_text(encoding="utf-8")).get("image_size")
        if isinstance(size, list) and len(size) == 2:
            return int(size[0]), int(size[1])
    return NATIVE_SIZE


def discover(root: Path, forced: str | None = None, mini_source: str | None = None) -> Layout:
    """The scenes under ``root``, sorted by stem. Raises ``FileNotFoundError`` for a non-CoVLA folder."""
    root = Path(root)
    kind = detect(root, forced)
    states = _stems(root / "states", ".jsonl")
    captions = _stems(root / "captions", ".jsonl")
    if kind == FULL:
        videos = _stems(root / "videos", ".mp4")
        stems = sorted(set(states) | set(videos))
        scenes = tuple(
            Scene(s, states.get(s, root / "states" / f"{s}.jsonl"), captions.get(s), video=videos.get(s))
            for s in stems
        )
        return Layout(FULL, root, scenes)
    if mini_source not in (None, "png", "tar", "video"):
        raise ValueError(f"mini_source must be png, tar or video, got {mini_source!r}")
    images = root / "images"
    dirs = {p.name: p for p in images.iterdir() if p.is_dir()} if images.is_dir() else {}
    tars = _stems(images, _TAR_SUFFIX)
    videos = _stems(root / "video_samples", ".mp4")
    keep = {"png": dirs, "tar": tars, "video": videos}
    if mini_source is not None:  # a forced source hides the others
        dirs, tars, videos = ({} if name != mini_source else keep[name] for name in ("png", "tar", "video"))
    stems = sorted(set(states) | set(dirs) | set(tars) | set(videos))
    scenes = tuple(
        Scene(
            s,
            states.get(s, root / "states" / f"{s}.jsonl"),
            captions.get(s),
            video=videos.get(s),
            image_dir=dirs.get(s),
            image_tar=tars.get(s),
        )
        for s in stems
    )
    return Layout(MINI, root, scenes, _mini_size(root))
