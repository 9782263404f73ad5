"""One front-to-back pass over a clip's frames, keeping (resized) only the frames that are needed.

CoVLA's frames live in one 20 Hz MP4 per scene (Full ``videos/``, Mini ``video_samples/``) or in an
image archive (Mini ``images/<scene>.tar.gz``). Both are read the same way: once, in order, with no
seeking, which is the cheapest way through a long-GOP video (a seek decodes from the previous key
frame, so per-frame seeking decodes the same frames many times). Every frame is decoded, also past
the last one needed, so the pass knows the clip's real frame count and can check it against the
states file; the benchmark's "decoded / frames in the clip" ratio is exactly 1.

Each kept frame is converted straight from the decoder's YUV picture to every size its roles need
(swscale's area filter when shrinking), so a 1928 x 1208 RGB copy never exists unless the native
size is asked for (``resize=None``). FFmpeg's own frame and slice threads decode.

A file that does not open (garbage, a truncated MP4 whose index is at its end) raises
:class:`MediaError`. Damage met during the pass (a corrupt packet or picture, a decoder error, as
a truncated MP4 whose index is at the front gives, or frame timestamps that skip frames) ends the
pass there but keeps what came before: :meth:`VideoClip.decode` returns the wanted frames decoded
in order up to the damage (the decoder is drained of the frames it still holds from good packets)
and leaves the :class:`MediaError`, with the index of the first frame lost, in ``damage``.
"""

from __future__ import annotations

import re
import tarfile
import time
import zlib
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path

import av
from PIL import Image

from poutine_label.images import DEFAULT_MAX_IMAGE_PIXELS, Resize, apply_resize, open_image

Wants = Mapping[int, Collection[Resize | None]]
Kept = dict[int, dict[Resize | None, Image.Image]]
_PNG_NAME = re.compile(r"(?:^|/)(\d+)\.png$")


class MediaError(Exception):
    """A clip's frames cannot be read: ``frame`` is the index where reading failed (None: at open)."""

    def __init__(self, frame: int | None, reason: str) -> None:
        super().__init__(reason)
        self.frame = frame
        self.reason = reason


@dataclass
class DecodeStats:
    """What decoding cost, summed over clips (the benchmark's figures come from here)."""

    clips: int = 0
    frames_in_clips: int = 0  # frames the clips hold (decoded count of each fully read clip)
    frames_decoded: int = 0
    frames_kept: int = 0
    seconds: float = 0.0


def _convert(frame: av.VideoFrame, resize: Resize | None) -> Image.Image:
    if resize is None:
        return frame.to_image()
    w, h = resize.output_size(frame.width, frame.height)
    if (w, h) == (frame.width, frame.height):
        return frame.to_image()
    shrink = w <= frame.width and h <= frame.height
    return frame.to_image(width=w, height=h, interpolation="AREA" if shrink else "BICUBIC")


class VideoClip:
    """An opened MP4: its size and header frame count, and :meth:`decode` for the single pass."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            self._container = av.open(str(self.path))
        except (av.FFmpegError, OSError) as exc:
            raise MediaError(None, f"cannot open the video ({exc})") from exc
        if not self._container.streams.video:
            self._container.close()
            raise MediaError(None, "the file has no video stream")
        self._stream = self._container.streams.video[0]
        self._stream.thread_type = "AUTO"
        self.width = int(self._stream.codec_context.width)
        self.height = int(self._stream.codec_context.height)
        self.header_frames: int | None = int(self._stream.frames) or None
        self.frames: int | None = None  # frames decoded in order, known after decode()
        self.damage: MediaError | None = None  # what ended decode() before the end of the file
        self.stats = DecodeStats()

    def __enter__(self) -> VideoClip:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._container.close()

    def _timestamp_index(self, frame: av.VideoFrame, first_pts: int | None) -> int | None:
        rate, base = self._stream.average_rate, self._stream.time_base
        if frame.pts is None or first_pts is None or not rate or not base:
            return None
        return round((frame.pts - first_pts) * base * rate)

    def decode(self, wants: Wants) -> Kept:
        """Decode every frame once, in order; return the wanted ones at their wanted sizes.

        The pass stops at the first damage: ``frames`` is then the number of frames decoded before
        it (the index of the first frame lost) and ``damage`` says what happened; the wanted frames
        before it are returned as usual. A pass that reaches the end leaves ``damage`` None.
        """
        kept: Kept = {}
        index = 0
        first_pts: int | None = None
        started = time.perf_counter()

        def take(frame: av.VideoFrame) -> None:
            nonlocal index, first_pts
            if frame.is_corrupt:
                raise MediaError(index, "corrupt picture: the file is truncated or damaged")
            if first_pts is None:
                first_pts = frame.pts
            stamped = self._timestamp_index(frame, first_pts)
            if stamped is not None and stamped != index:
                raise MediaError(index, f"decoded frame {index} carries the timestamp of frame {stamped}")
            roles = wants.get(index)
            if roles:
                kept[index] = {r: _convert(frame, r) for r in roles}
            index += 1

        try:
            try:
                for packet in self._container.demux(self._stream):
                    if packet.is_corrupt:
                        self._drain(take)
                        raise MediaError(index, "corrupt packet: the file is truncated or damaged")
                    for frame in packet.decode():
                        take(frame)
            except av.FFmpegError as exc:
                self._drain(take)
                raise MediaError(index, f"decoding failed ({exc})") from exc
        except MediaError as exc:
            self.damage = exc
        finally:
            self.stats.frames_decoded += index
            self.stats.frames_kept += len(kept)
            self.stats.seconds += time.perf_counter() - started
        self.frames = index
        return kept

    def _drain(self, take: Callable[[av.VideoFrame], None]) -> None:
        """Hand ``take`` the frames the decoder still holds from the packets before a damaged one
        (frame threads keep a few); a decoder error ends the draining."""
        try:
            for frame in self._stream.codec_context.decode(None):
                take(frame)
        except av.FFmpegError:
            pass


def read_archive(
    path: Path, wants: Wants, kept: Kept | None = None, *, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
) -> Kept:
    """Mini's ``images/<scene>.tar.gz``, streamed once; returns the wanted frames (a PNG over
    ``max_pixels``, the reader's pixel limit, is refused before it is decoded).

    The frames go into ``kept`` (a new dict when None) as they are read, so a caller that passes
    one still has those read before a :class:`MediaError` (a truncated or corrupt archive).
    """
    kept = {} if kept is None else kept
    last = None
    try:
        with tarfile.open(path, mode="r|gz") as archive:
            for member in archive:
                match = _PNG_NAME.search(member.name)
                if not member.isfile() or match is None:
                    continue
                last = index = int(match.group(1))
                roles = wants.get(index)
                if not roles:
                    continue
                handle = archive.extractfile(member)
                if handle is None:
                    continue
                with open_image(handle.read(), max_pixels=max_pixels) as img:
                    img.load()
                    kept[index] = {r: apply_resize(img, r) for r in roles}
    except (tarfile.TarError, EOFError, zlib.error, OSError, ValueError) as exc:
        raise MediaError(last, f"cannot read the image archive ({exc})") from exc
    return kept


@dataclass(frozen=True, slots=True)
class VideoFrameImage:
    """One video frame re-opened by its ref (for the report): seeks to the key frame, decodes forward."""

    path: Path
    index: int
    ref: str

    def load(self, resize: Resize | None = None) -> Image.Image:
        try:
            with av.open(str(self.path)) as container:
                stream = container.streams.video[0]
                rate, base = stream.average_rate, stream.time_base
                start = stream.start_time or 0
                if not (rate and base):  # no usable timestamps: count frames from the start
                    for count, frame in enumerate(container.decode(stream)):
                        if count == self.index:
                            return _convert(frame, resize)
                    raise OSError(f"{self.path}: the video has no frame {self.index}")
                container.seek(start + int(self.index / (rate * base)), stream=stream, backward=True)
                for frame in container.decode(stream):
                    at = None if frame.pts is None else round((frame.pts - start) * base * rate)
                    if at == self.index:
                        return _convert(frame, resize)
                    if at is None or at > self.index:
                        break
        except av.FFmpegError as exc:
            raise OSError(f"{self.path}: cannot decode frame {self.index} ({exc})") from exc
        raise OSError(f"{self.path}: the video has no frame {self.index}")


@dataclass(frozen=True, slots=True)
class ArchiveFrameImage:
    """One PNG of a Mini image archive re-opened by its ref (streams the archive up to it)."""

    path: Path
    index: int
    ref: str
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS

    def load(self, resize: Resize | None = None) -> Image.Image:
        try:
            kept = read_archive(self.path, {self.index: (resize,)}, max_pixels=self.max_pixels)
        except MediaError as exc:
            raise OSError(f"{self.path}: {exc.reason}") from exc
        if self.index not in kept:
            raise OSError(f"{self.path}: the archive has no frame {self.index}")
        return kept[self.index][resize]
