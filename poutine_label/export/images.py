"""Training images: at most 512 x 512 px, JPEG, written once under ``images/``, named by their hash.

The paper downsampled every camera image to at most H x W = 512 x 512 before training. Naming a
file by the hash of its bytes makes the folder content-addressed: the same picture used by two
samples (a CoVLA frame that is t = 0 of one annotation frame and t = -1 s of the next), or by two
exports into the same folder, is stored once, and a re-export rewrites nothing. Records reference
images by the path relative to the export folder, so the folder can be moved as a whole.
"""

from __future__ import annotations

import io
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

from poutine_label.export.tmpfiles import write_atomic
from poutine_label.frames import View
from poutine_label.hashing import bytes_hash
from poutine_label.images import ImagePolicy, Resize

EXPORT_MAX_SIZE = (512, 512)
JPEG_QUALITY = 92


class FitPolicy(ImagePolicy):
    """A reader image policy that shrinks every view to fit the export size (aspect kept).

    Readers that decode video (CoVLA) resize frames as they decode them; handing them this policy
    keeps a clip's frames at 512 px in memory instead of 1928 x 1208.
    """

    def resize_for(self, *, is_current_front: bool) -> Resize:
        return Resize("fit", *self.other_max)


def fit_policy(max_size: tuple[int, int] = EXPORT_MAX_SIZE) -> FitPolicy:
    return FitPolicy(other_max=max_size)


@dataclass
class ImageWriter:
    """Writes each distinct image once; remembers recent source refs to skip re-encoding."""

    out_dir: Path
    max_size: tuple[int, int] = EXPORT_MAX_SIZE
    cache_size: int = 4096
    paths: set[str] = field(default_factory=set)  # every relative path this writer handed out
    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)  # path -> (width, height)
    _recent: OrderedDict[str, str] = field(default_factory=OrderedDict, repr=False)

    def size(self, rel: str) -> tuple[int, int]:
        """(width, height) of an image this writer handed out."""
        return self.sizes[rel]

    def add(self, view: View) -> str:
        """Shrink, encode and store one view; returns ``images/<aa>/<hash>.jpg``."""
        ref = f"{view.source.ref}|{self.max_size[0]}x{self.max_size[1]}"
        if ref in self._recent:
            self._recent.move_to_end(ref)
            return self._recent[ref]
        img = view.load(Resize("fit", *self.max_size))
        buf = io.BytesIO()
        img.save(buf, format="JPEG", quality=JPEG_QUALITY)
        data = buf.getvalue()
        digest = bytes_hash(data).split(":", 1)[1]
        rel = f"images/{digest[:2]}/{digest}.jpg"
        path = self.out_dir / rel
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(path, lambda tmp: tmp.write_bytes(data))
        self.paths.add(rel)
        self.sizes[rel] = img.size
        self._recent[ref] = rel
        if len(self._recent) > self.cache_size:
            self._recent.popitem(last=False)
        return rel
