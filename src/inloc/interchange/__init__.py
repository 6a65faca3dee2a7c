"""COLMAP and kapture in and out (issue 15).

Both formats store poses world -> camera as ``qw qx qy qz tx ty tz`` (COLMAP images.txt; kapture
trajectories.txt: "the rotation quaternion from world to device (same as in colmap)"), our convention too:
poses pass unchanged. Pixels differ: COLMAP (and kapture, which uses COLMAP's camera models) put the centre
of the top-left pixel at (0.5, 0.5), we put it at (0, 0), so principal points shift by 0.5 px at the
boundary. Only undistorted pinhole models (PINHOLE, SIMPLE_PINHOLE) are read; a floor (its own coordinate
frame) is one model / one kapture folder (``OUT/<floor>/``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..geometry import Camera, Pose

PIXEL_SHIFT = 0.5  # their principal point = ours + 0.5 (pixel-centre conventions, see above)


@dataclass(frozen=True)
class CameraRecord:
    """One posed image to export (or read back)."""

    name: str  # image name, relative to the images folder
    camera: Camera
    pose: Pose | None  # world -> camera; None: not localized
    floor: str = "scene"
    image_path: Path | None = None  # source file (linked / copied into a kapture's records_data)
    depth: Callable[[], np.ndarray] | None = None  # HxW z-depth in metres (NaN / <= 0: none), for kapture


def by_floor(records: list[CameraRecord]) -> dict[str, list[CameraRecord]]:
    out: dict[str, list[CameraRecord]] = {}
    for r in records:
        out.setdefault(r.floor, []).append(r)
    return out


def database_records(dataset, names: list[str] | None = None, with_depth: bool = False) -> list[CameraRecord]:
    """Records of a Dataset's database images (depth = z of their XYZ in the camera frame)."""
    db = dataset.database if names is None else [dataset.db_by_name()[n] for n in names]

    def depth_of(d):
        def load() -> np.ndarray:
            X = d.load_xyz().reshape(-1, 3).astype(np.float64)
            z = (X @ d.pose.R.T + d.pose.t)[:, 2]
            return z.reshape(d.camera.height, d.camera.width)

        return load

    return [
        CameraRecord(d.name, d.camera, d.pose, d.floor, d.image_path, depth_of(d) if with_depth else None) for d in db
    ]


def result_records(
    results,
    floor_of: dict[str, str] | None = None,
    image_of: dict[str, Path] | None = None,
    localized_only: bool = True,
) -> list[CameraRecord]:
    """Records of localization results (``LocalizationResult``s with their query camera); the floor is the
    best database image's (``floor_of``: database name -> floor)."""
    out = []
    for r in results:
        if r.camera is None or r.pose is None or (localized_only and not r.localized):
            continue
        floor = (floor_of or {}).get(r.db_name, "scene") if r.db_name else "scene"
        out.append(CameraRecord(r.query, r.camera, r.pose, floor, (image_of or {}).get(r.query)))
    return out
