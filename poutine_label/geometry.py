"""Geometry shared by readers, the audit and the report: camera models and projection.

Camera models turn ego-frame points (+x forward, +y left, +z up, metres) into pixels of the camera's
native image. Both dataset models are here so that the store can keep a calibration as JSON and the
report can project without the reader:

* :class:`WaymoCamera`: WOD's model, extrinsic camera -> vehicle, intrinsics
  ``[f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3]``, camera frame x forward / y left / z up, OpenCV-style
  distortion (as ``camera_model.cc``; points whose radial factor leaves [0.8, 1.2] are invalid);
* :class:`PinholeCamera`: CoVLA's model, extrinsic ego -> OpenCV camera (x right, y down, z forward)
  and a 3 x 3 ``K``.

Points behind the camera are dropped (``valid`` is False).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np


class CameraModel(Protocol):
    @property
    def kind(self) -> str:
        """The model's name in JSON ("waymo", "pinhole"); read-only, as on the frozen dataclasses."""
        ...

    def project(self, points_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project N x 3 ego points; returns (N x 2 pixels, N valid flags)."""
        ...

    def to_json(self) -> dict[str, Any]: ...


def _points(points_xyz: np.ndarray) -> np.ndarray:
    pts = np.asarray(points_xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"points must be N x 2 or N x 3, got {pts.shape}")
    if pts.shape[1] == 2:
        pts = np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)
    return pts


@dataclass(frozen=True)
class WaymoCamera:
    extrinsic: np.ndarray  # 4 x 4, camera -> vehicle
    intrinsic: np.ndarray  # 9: f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3
    kind: str = "waymo"

    def __post_init__(self) -> None:
        object.__setattr__(self, "extrinsic", np.asarray(self.extrinsic, dtype=np.float64).reshape(4, 4))
        intr = np.zeros(9)
        given = np.asarray(self.intrinsic, dtype=np.float64).ravel()
        intr[: len(given)] = given[:9]
        object.__setattr__(self, "intrinsic", intr)

    def project(self, points_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts = _points(points_xyz)
        homo = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
        cam = (np.linalg.inv(self.extrinsic) @ homo.T).T[:, :3]
        x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
        valid = x > 0
        safe_x = np.where(valid, x, 1.0)
        un, vn = -y / safe_x, -z / safe_x
        f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 = self.intrinsic
        r2 = un * un + vn * vn
        radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        und = un * radial + 2.0 * p1 * un * vn + p2 * (r2 + 2.0 * un * un)
        vnd = vn * radial + p1 * (r2 + 2.0 * vn * vn) + 2.0 * p2 * un * vn
        valid &= (radial >= 0.8) & (radial <= 1.2)
        uv = np.stack([f_u * und + c_u, f_v * vnd + c_v], axis=1)
        return uv, valid

    def to_json(self) -> dict[str, Any]:
        return {
            "model": self.kind,
            "extrinsic": self.extrinsic.tolist(),
            "intrinsic": self.intrinsic.tolist(),
        }


@dataclass(frozen=True)
class PinholeCamera:
    extrinsic: np.ndarray  # 4 x 4 (or 3 x 4), ego -> OpenCV camera
    intrinsic: np.ndarray  # 3 x 3 K
    kind: str = "pinhole"

    def __post_init__(self) -> None:
        ext = np.asarray(self.extrinsic, dtype=np.float64)
        if ext.shape == (3, 4):
            ext = np.vstack([ext, [0.0, 0.0, 0.0, 1.0]])
        object.__setattr__(self, "extrinsic", ext.reshape(4, 4))
        object.__setattr__(self, "intrinsic", np.asarray(self.intrinsic, dtype=np.float64).reshape(3, 3))

    def project(self, points_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts = _points(points_xyz)
        homo = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
        cam = (self.extrinsic @ homo.T).T[:, :3]
        valid = cam[:, 2] > 0
        pix = (self.intrinsic @ cam.T).T
        z = np.where(valid, pix[:, 2], 1.0)
        return pix[:, :2] / z[:, None], valid

    def to_json(self) -> dict[str, Any]:
        return {
            "model": self.kind,
            "extrinsic": self.extrinsic.tolist(),
            "intrinsic": self.intrinsic.tolist(),
        }


def camera_from_json(data: dict[str, Any]) -> CameraModel:
    kind = data.get("model")
    if kind == "waymo":
        return WaymoCamera(np.asarray(data["extrinsic"]), np.asarray(data["intrinsic"]))
    if kind == "pinhole":
        return PinholeCamera(np.asarray(data["extrinsic"]), np.asarray(data["intrinsic"]))
    raise ValueError(f"unknown camera model {kind!r}")


def scale_pixels(uv: np.ndarray, native: tuple[int, int], shown: tuple[int, int]) -> np.ndarray:
    """Map pixels of a native (W, H) image onto a resized (W, H) copy."""
    sx = shown[0] / native[0]
    sy = shown[1] / native[1]
    return np.asarray(uv, dtype=np.float64) * np.array([sx, sy])
