"""The CoVLA reader plugin (entry point ``covla``): Full and Mini releases as downloaded.

Modules: :mod:`.layout` (where each scene's files are), :mod:`.jsonstream` (the three JSONL
encodings, keyed by frame id), :mod:`.trajectory` (4 Hz past and future rebuilt by chaining the
per-frame 3 s futures; the intent is the core toolkit's rule), :mod:`.video` (one decoding
pass per clip, resized on decode), :mod:`.camera` (calibration and overlay projection) and
:mod:`.reader` (the :class:`CovlaReader` itself). The format facts come from
``shared/reference/covla.md``; see ``README.md`` next to this file for the user-facing summary.
"""

from poutine_label_covla.reader import CovlaReader

__all__ = ["CovlaReader"]
