"""The front camera of a CoVLA record, and projection of ego-frame points for overlays.

Every state record carries ``intrinsic_matrix`` (3 x 3 K; fx = fy = 2648, cx = 964, cy = 604 for
1928 x 1208 in the tutorial's sample) and ``extrinsic_matrix`` (4 x 4, or 3 x 4 in some copies),
which maps an ego point [x, y, z, 1] (x forward, y left, z up, origin on the road below the
camera) *directly* to OpenCV camera coordinates (x right, y down, z forward): no inverse. The
projection is :class:`~poutine_label.geometry.PinholeCamera`: E·[p, 1], K, divide by depth; points
at or behind the camera plane (depth <= 0) are dropped. No height offset is added (a third-party
"+0.6 m" hack is wrong, see the reference).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from poutine_label.frames import CameraCalibration
from poutine_label.geometry import PinholeCamera, scale_pixels

FRONT = "FRONT"


def calibration_from_record(record: Mapping[str, Any], width: int, height: int) -> CameraCalibration | None:
    """The record's front camera for images of ``width`` x ``height``; ``None`` if the matrices are unusable."""
    try:
        extrinsic = np.asarray(record["extrinsic_matrix"], dtype=np.float64)
        intrinsic = np.asarray(record["intrinsic_matrix"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        return None
    if extrinsic.shape not in ((4, 4), (3, 4)) or intrinsic.shape != (3, 3):
        return None
    if not (np.all(np.isfinite(extrinsic)) and np.all(np.isfinite(intrinsic))):
        return None
    return CameraCalibration(FRONT, int(width), int(height), PinholeCamera(extrinsic, intrinsic))


def overlay_pixels(
    calibration: CameraCalibration,
    points_xyz: np.ndarray,
    shown_size: tuple[int, int] | None = None,
    *,
    inside_only: bool = True,
) -> np.ndarray:
    """Pixels of the points in front of the camera (N x 2 or N x 3 ego points; z = 0 when absent).

    Points behind the camera are dropped; with ``inside_only`` so are pixels outside the native
    image. ``shown_size`` maps the pixels onto a resized copy of the image.
    """
    uv, valid = calibration.model.project(np.asarray(points_xyz, dtype=np.float64))
    if inside_only:
        valid &= (
            (uv[:, 0] >= 0)
            & (uv[:, 0] < calibration.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < calibration.height)
        )
    uv = uv[valid]
    if shown_size is not None:
        uv = scale_pixels(uv, (calibration.width, calibration.height), shown_size)
    return uv
