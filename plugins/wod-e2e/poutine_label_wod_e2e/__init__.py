"""The ``wod-e2e`` reader plugin (WOD vision-based end-to-end driving, read without TensorFlow)."""

from poutine_label_wod_e2e.reader import CAMERAS, WodE2EReader

__all__ = ["CAMERAS", "WodE2EReader"]
