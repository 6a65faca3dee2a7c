"""The in-memory model every reader produces: database images, queries, scans.

Everything is world(floor) -> camera (see ``inloc.geometry``). Pixel data and 3D points are loaded
lazily through small picklable "source" objects so a Dataset of 10k images costs kilobytes and can be
shipped to dask workers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from ..errors import InLocError
from ..geometry import Camera, Pose
from . import imageio


class XYZSource(Protocol):
    """Anything that yields an HxWx3 float32 array of WORLD points (NaN = no point)."""

    def load(self) -> np.ndarray: ...


class PointSource(Protocol):
    """Anything that yields (Nx3 float32 world points, Nx3 uint8 RGB colours)."""

    def load(self) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class ArrayXYZ:
    """XYZ held in memory (tests, synthetic data before export)."""

    xyz: np.ndarray

    def load(self) -> np.ndarray:
        return np.asarray(self.xyz, dtype=np.float32)


@dataclass(frozen=True)
class ArrayPoints:
    xyz: np.ndarray
    rgb: np.ndarray

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.xyz, np.float32), np.asarray(self.rgb, np.uint8)


@dataclass(frozen=True)
class DatabaseImage:
    """A database view with known pose and per-pixel 3D."""

    name: str  # unique within the dataset (a relative path for the InLoc layout)
    image_path: Path
    camera: Camera
    pose: Pose  # world(floor) -> camera
    floor: str  # floor / scene id; poses of different floors live in different frames
    scan: str | None  # the scan (point cloud) this view was cut from, if any
    xyz_source: XYZSource

    def load_image(self) -> np.ndarray:
        """HxWx3 uint8 RGB."""
        img = imageio.read_rgb(self.image_path)
        if img.shape[:2] != (self.camera.height, self.camera.width):
            raise InLocError(
                f"image is {img.shape[1]}x{img.shape[0]}, camera says {self.camera.width}x{self.camera.height}",
                self.image_path,
            )
        return img

    def load_xyz(self) -> np.ndarray:
        """HxWx3 float32 world points, NaN where there is no 3D point."""
        xyz = np.asarray(self.xyz_source.load(), dtype=np.float32)
        if xyz.shape != (self.camera.height, self.camera.width, 3):
            raise InLocError(
                f"XYZ has shape {xyz.shape}, expected {(self.camera.height, self.camera.width, 3)}", self.image_path
            )
        return xyz


@dataclass(frozen=True)
class Query:
    name: str
    image_path: Path
    camera: Camera | None  # None: could not be determined (``problem`` says why; the query fails alone)
    pose: Pose | None = None  # reference pose, if known (never read by the localizer)
    floor: str | None = None
    problem: str | None = None  # why this query cannot be localized, found while listing it (e.g. no header)

    def load_image(self) -> np.ndarray:
        """The full-size upright RGB image."""
        return imageio.read_rgb(self.image_path)

    def working_camera(self, max_side: int | None) -> Camera:
        """The camera of the image as ``load(max_side)`` returns it (scaled when the image is shrunk)."""
        if self.camera is None:
            raise InLocError(self.problem or "no camera for this query", self.image_path)
        w, h = imageio.fit_size(self.camera.width, self.camera.height, max_side)
        return self.camera if (w, h) == (self.camera.width, self.camera.height) else self.camera.scaled(w, h)

    def load(self, max_side: int | None = None) -> tuple[np.ndarray, Camera]:
        """(RGB, camera) for localization: the size is checked against the camera from the header first
        (InLocError on a mismatch), then the image is decoded shrunk to ``max_side`` (config
        ``image.max_side``) with the camera scaled to match, so a huge photo costs no full-size decode."""
        cam = self.working_camera(max_side)
        w, h = imageio.image_size(self.image_path)
        if (w, h) != (self.camera.width, self.camera.height):
            raise InLocError(
                f"query image is {w}x{h} but its camera is {self.camera.width}x{self.camera.height} "
                "(wrong intrinsics?)",
                self.image_path,
            )
        rgb = imageio.read_rgb(self.image_path, max_side)
        if (rgb.shape[1], rgb.shape[0]) != (cam.width, cam.height):  # cannot happen: one size rule (fit_size)
            raise InLocError(
                f"decoded {rgb.shape[1]}x{rgb.shape[0]}, expected {cam.width}x{cam.height}", self.image_path
            )
        return rgb, cam


@dataclass(frozen=True, eq=False)
class ArrayQuery(Query):
    """A query whose pixels are already in memory (an HTTP upload): no file behind ``image_path``."""

    rgb: np.ndarray | None = None

    def load_image(self) -> np.ndarray:
        if self.rgb is None:
            raise InLocError(f"query {self.name}: no image data")
        return self.rgb

    def load(self, max_side: int | None = None) -> tuple[np.ndarray, Camera]:
        """As ``Query.load``, from the pixels in memory (shrunk to ``max_side`` the same way)."""
        import cv2

        rgb, cam = self.load_image(), self.working_camera(max_side)
        if (rgb.shape[1], rgb.shape[0]) != (self.camera.width, self.camera.height):
            raise InLocError(
                f"query image is {rgb.shape[1]}x{rgb.shape[0]} but its camera is "
                f"{self.camera.width}x{self.camera.height} (wrong intrinsics?)",
                self.name,
            )
        if (cam.width, cam.height) != (rgb.shape[1], rgb.shape[0]):
            rgb = cv2.resize(rgb, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        return rgb, cam


@dataclass(frozen=True)
class Scan:
    """A coloured point cloud in its floor's frame (DensePV renders it)."""

    name: str
    floor: str
    points: PointSource
    scan_to_floor: np.ndarray = field(default_factory=lambda: np.eye(4))  # already applied by load()

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        xyz, rgb = self.points.load()
        if xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.shape != xyz.shape:
            raise InLocError(f"scan {self.name}: points {xyz.shape} / colours {rgb.shape} are not Nx3")
        return xyz, rgb


@dataclass
class Dataset:
    """The whole in-memory model: what every reader returns and every writer takes."""

    name: str
    database: list[DatabaseImage]
    queries: list[Query] = field(default_factory=list)
    scans: dict[str, Scan] = field(default_factory=dict)
    query_floors: tuple[str, ...] = ()  # floors on which queries were taken (others are confusers)
    missing_scans: dict[str, Path] = field(default_factory=dict)  # scan -> its expected point-cloud file,
    # absent on disk (``build_database`` decides)

    def __post_init__(self) -> None:
        names = [d.name for d in self.database]
        if len(set(names)) != len(names):
            raise InLocError(f"dataset {self.name}: duplicate database image names")

    @property
    def floors(self) -> list[str]:
        return sorted({d.floor for d in self.database})

    def db_by_name(self) -> dict[str, DatabaseImage]:
        return {d.name: d for d in self.database}

    def reference_poses(self) -> dict[str, Pose]:
        return {q.name: q.pose for q in self.queries if q.pose is not None}

    def require_database(self) -> None:
        if not self.database:
            raise InLocError(f"dataset {self.name}: the database is empty")
