"""A clip's needed frames, read in one pass the first time any of them is looked at.

The reader yields a clip's annotation frames before any pixel is decoded: each view's image source
is a :class:`ClipFrameImage` pointing into the clip's shared :class:`ClipFrames`. The first
``load()`` of any view runs the single pass (:mod:`.video`) for all the frames the clip's
annotation frames need, at the sizes their roles need; later loads are lookups. So work that never
looks at pixels decodes nothing: ``datasets dump`` without ``--images``, ``prompt``,
``run --dry-run``, a resumed run whose captions are stored, and a feeder worker skipping other
workers' clips. Memory holds the kept frames of the clips whose frames are still referenced: one
clip, or two while a consumer's batch spans a clip boundary.

A clip damaged part way (a video truncated near its end, a corrupt packet, a decoded frame count
below the states file's, an archive that breaks off) keeps the frames read before the damage;
each load of a frame after it fails with an ``OSError`` naming the file, the frame and why the
clip ends there (:meth:`ClipFrames.lost` gives that reason without raising, so the reader can
name such frames as bad input instead of yielding them once the clip has been read). A clip that
cannot be read at all (it does not open, or decodes to more frames than the states file has, so
the alignment is in doubt) fails every load. Either way the outcome is kept, so the clip is not
decoded again for its other frames, and the pipeline and ``datasets dump`` report each failing
frame as bad input and skip it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from PIL import Image

from poutine_label.images import DEFAULT_MAX_IMAGE_PIXELS, Resize, apply_resize
from poutine_label_covla.video import (
    DecodeStats,
    Kept,
    MediaError,
    VideoClip,
    Wants,
    read_archive,
)


@dataclass
class ClipFrames:
    """The frames ``wants`` names of one video (``kind="video"``) or Mini image archive (``"tar"``)."""

    path: Path
    kind: str
    wants: Wants
    expected_frames: int  # the states file's record count
    stats: DecodeStats = field(default_factory=DecodeStats)
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS  # the reader's pixel limit (archive PNGs)
    _kept: Kept | None = field(default=None, init=False, repr=False)
    _lost: str | None = field(default=None, init=False, repr=False)  # why wanted frames are missing

    def read(self) -> None:
        """Run the single pass now, if it has not run yet."""
        if self._kept is None:
            self._kept = {}
            self._lost = self._read_video() if self.kind == "video" else self._read_archive()

    def _read_video(self) -> str | None:
        assert self._kept is not None
        try:
            clip = VideoClip(self.path)
        except MediaError as exc:
            return f"{exc.reason} (the clip's frames are skipped)"
        with clip:
            try:
                self._kept.update(clip.decode(self.wants))
            finally:
                self.stats.clips += 1
                self.stats.frames_decoded += clip.stats.frames_decoded
                self.stats.frames_kept += clip.stats.frames_kept
                self.stats.seconds += clip.stats.seconds
        decoded = clip.frames or 0
        self.stats.frames_in_clips += decoded
        if clip.damage is not None:
            return f"the video ends at frame {decoded} ({clip.damage.reason})"
        if decoded < self.expected_frames:
            return (
                f"the video ends at frame {decoded}, the states file has {self.expected_frames} records "
                "(truncated or corrupt)"
            )
        if decoded > self.expected_frames:
            self._kept.clear()
            return (
                f"the video decodes to {decoded} frames, the states file has {self.expected_frames} "
                "records (the clip's frames are skipped)"
            )
        return None

    def _read_archive(self) -> str | None:
        assert self._kept is not None
        try:
            read_archive(self.path, self.wants, self._kept, max_pixels=self.max_pixels)
        except MediaError as exc:
            where = f"near frame {exc.frame}" if exc.frame is not None else "before its first frame"
            return f"the image archive breaks off {where} ({exc.reason})"
        return None

    def lost(self, index: int) -> str | None:
        """Why frame ``index`` could not be read, once the pass has run; None when it was read
        (or the pass has not run yet)."""
        if self._kept is None or index in self._kept:
            return None
        return self._lost or "the frame is not in the clip"

    def image(self, index: int, role: Resize | None) -> Image.Image:
        self.read()
        assert self._kept is not None
        image = self._kept.get(index, {}).get(role)
        if image is None:
            reason = self.lost(index) or "the frame is not kept at that size"
            raise OSError(f"{self.path} [frame {index}]: {reason}")
        return image


@dataclass(frozen=True, slots=True)
class ClipFrameImage:
    """One view's image: frame ``index`` of a :class:`ClipFrames`, kept at the size of ``role``."""

    clip: ClipFrames
    index: int
    role: Resize | None
    ref: str

    def load(self, resize: Resize | None = None) -> Image.Image:
        return apply_resize(self.clip.image(self.index, self.role), resize)
