"""The ``wod-e2e`` reader plugin (WOD vision-based end-to-end driving, read without TensorFlow)."""

from poutine_label_wod_e2e.proto import CAMERAS
from poutine_label_wod_e2e.reader import WodE2EReader

__all__ = ["CAMERAS", "WodE2EReader"]
