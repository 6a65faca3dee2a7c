"""Dataset sources: a small JSON-able spec that names where a dataset comes from, so a built database
can re-open its images, 3D points and scans later (and on other machines).

Kinds:
  * ``inloc`` - an InLoc-layout folder (the real InLoc data, or a synthetic building);
  * ``rgbd``  - a 7-Scenes-style RGB-D frames folder with frame selection and calibration;
  * ``kapture`` - a kapture dataset with depth maps (``inloc.interchange.kapture_io``), or a folder of them
    (one per floor).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import InLocError
from ..geometry import Pose
from . import rgbd_frames as rf
from .imageio import read_matrix
from .inloc_layout import read_inloc_layout
from .model import Dataset


@dataclass
class SourceSpec:
    kind: str  # "inloc" | "rgbd" | "kapture"
    root: str
    frames: str | None = None  # rgbd: "START:STOP:STEP"
    color_intrinsics: str | None = None  # rgbd: K file or "fx,fy,cx,cy" (default: 7-Scenes Kinect colour)
    depth_intrinsics: str | None = None  # rgbd: K file or "fx,fy,cx,cy" (default: root's camera-intrinsics.txt)
    depth_to_color: str | None = None  # rgbd: "tx,ty,tz" metres or a 4x4 file (default: 7-Scenes Kinect)
    registered: bool = False  # rgbd: depth already in the colour camera
    floor: str = "scene"
    skip_bad: bool = False  # leave out bad inputs with a warning (default: list them all, stop)

    def to_dict(self) -> dict:
        return asdict(self)


def detect_kind(root: str | Path) -> str:
    root = Path(root)
    if (root / "database" / "cutouts").is_dir():
        return "inloc"
    if any(root.glob("frame-*.color.*")) or any((root / "frames").glob("frame-*.color.*")):
        return "rgbd"
    if (root / "sensors" / "sensors.txt").is_file() or (
        root.is_dir() and any((p / "sensors" / "sensors.txt").is_file() for p in root.iterdir() if p.is_dir())
    ):
        return "kapture"
    raise InLocError(
        "not a dataset: expected an InLoc layout (database/cutouts/), RGB-D frames "
        "(frame-N.color.*, directly or under frames/) or a kapture (sensors/sensors.txt)",
        root,
    )


def make_spec(root: str | Path, **kw) -> SourceSpec:
    root = Path(root).resolve()
    return SourceSpec(kind=kw.pop("kind", None) or detect_kind(root), root=str(root), **kw)


def load_source(spec: SourceSpec, as_queries: bool = False) -> Dataset:
    """Open the dataset a spec names (database side, or its frames as queries for ``rgbd``)."""
    if spec.kind == "inloc":
        return read_inloc_layout(spec.root, skip_bad=spec.skip_bad)
    if spec.kind == "rgbd":
        color, depth, d2c = _rgbd_calibration(spec)
        return rf.read_rgbd_frames(
            spec.root,
            rf.parse_frame_range(spec.frames),
            color_camera=color,
            depth_camera=depth,
            depth_to_color=d2c,
            registered=spec.registered,
            floor=spec.floor,
            as_queries=as_queries,
            skip_bad=spec.skip_bad,
        )
    if spec.kind == "kapture":
        from ..interchange.kapture_io import read_kapture  # optional: the kapture package

        return read_kapture(spec.root, spec.floor, as_queries=as_queries)
    raise InLocError(f"unknown dataset kind {spec.kind!r}")


def _rgbd_calibration(spec: SourceSpec):
    """(colour Camera, depth Camera, depth->colour Pose | None) of an ``rgbd`` spec. Defaults: the
    7-Scenes Kinect calibration (colour) and ``camera-intrinsics.txt`` of the folder (depth)."""
    root = Path(spec.root)
    w, h = rf.frame_size(root)
    color = (
        rf.parse_intrinsics(spec.color_intrinsics, w, h)
        if spec.color_intrinsics
        else rf.SEVEN_SCENES_KINECT.color_camera.scaled(w, h)
    )
    k_file = root / "camera-intrinsics.txt"
    if spec.depth_intrinsics:
        depth = rf.parse_intrinsics(spec.depth_intrinsics, w, h)
    elif k_file.is_file():
        depth = rf.parse_intrinsics(str(k_file), w, h)
    else:
        raise InLocError("no depth intrinsics: pass --depth-intrinsics or add camera-intrinsics.txt", root)
    if spec.registered:
        return color, color, None
    if spec.depth_to_color is None:
        d2c = rf.SEVEN_SCENES_KINECT.depth_to_color
    elif Path(spec.depth_to_color).is_file():
        d2c = Pose.from_matrix(read_matrix(spec.depth_to_color, (4, 4)))
    else:
        try:
            t = np.array([float(v) for v in spec.depth_to_color.split(",")])
        except ValueError:
            raise InLocError(f"--depth-to-color must be 'tx,ty,tz' or a 4x4 file, got {spec.depth_to_color!r}")
        if t.shape != (3,):
            raise InLocError(f"--depth-to-color must be 'tx,ty,tz' or a 4x4 file, got {spec.depth_to_color!r}")
        d2c = Pose(np.eye(3), t)
    return color, depth, d2c
