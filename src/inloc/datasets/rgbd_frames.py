"""7-Scenes-style RGB-D frames: ``frame-N.color.(jpg|png)``, ``frame-N.depth.png``, ``frame-N.pose.txt``.

Files lie directly in ``root`` or under ``root/frames/``. ``pose.txt`` is the 4x4 camera-to-world matrix
of the DEPTH camera; depth is uint16 (``depth_scale`` units per metre, 1000 = mm), 0 = no measurement.

Colour and depth are two sensors. Unless ``registered=True`` (depth already in the colour camera),
depth is registered into the colour image: back-project with the depth intrinsics, move by the
depth -> colour extrinsic, re-project with the colour intrinsics, z-buffer (nearest point wins). Reading
3D at the same pixel of an unregistered pair biases every pose by ~3 deg on 7-Scenes (see the data README).
The XYZ stored at a colour pixel lies on that pixel's ray at the z of the winning point, so it
re-projects exactly onto its own pixel. Frames are selected by their NUMBER N (not list position):
``range(300, 1000, 10)`` -> frames 300, 310, ...; a slice with ``None`` bounds spans what exists.

7-Scenes defaults (``SEVEN_SCENES_KINECT``): depth intrinsics from ``camera-intrinsics.txt``
(f = 585, c = (320, 240)); colour fx 532.57, fy 531.54, c = (320, 240), no rotation, and the published
depth/colour offset of (2.3, 0.6, 1.1) cm (quoted by the data README). Its sign is not stated there; in our
convention ``X_colour = R X_depth + t`` the data say ``t = -(2.3, 0.6, 1.1) cm`` (the offset is the colour
camera's centre in the depth frame): on redkitchen, depth edges land 1.9 px from colour edges with that
sign, 2.9 px with no translation and 4.0 px with the opposite sign (benchmarks/rgbd_registration.py).
Sub-5 cm / 5 deg results on this data measure this calibration as much as the method.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InLocError, report_bad
from ..geometry import Camera, Pose
from . import imageio
from .model import DatabaseImage, Dataset, Query, Scan

FRAME_RE = re.compile(r"^frame-(?P<n>\d+)\.color\.(?:jpg|jpeg|png)$", re.I)
MAX_ORTHO_ERROR = 1e-2  # pose.txt rotations are printed with ~8 digits (7-Scenes: up to 4e-4 off)


@dataclass(frozen=True)
class KinectCalibration:
    """A colour/depth rig: colour intrinsics, fallback depth intrinsics, depth -> colour extrinsic."""

    color_camera: Camera
    depth_camera: Camera  # used only when the folder has no camera-intrinsics.txt
    depth_to_color: Pose  # X_color = R X_depth + t (metres)


SEVEN_SCENES_KINECT = KinectCalibration(
    color_camera=Camera(532.57, 531.54, 320.0, 240.0, 640, 480),
    depth_camera=Camera(585.0, 585.0, 320.0, 240.0, 640, 480),
    # the colour camera sits at (2.3, 0.6, 1.1) cm in the depth frame, hence t = -c (see module doc)
    depth_to_color=Pose(np.eye(3), -np.array([0.023, 0.006, 0.011])),
)


# ------------------------------------------------------------------------------------------ parsing
def parse_intrinsics(spec: str | Path, width: int, height: int) -> Camera:
    """A 3x3 K text file path, or ``"fx,fy,cx,cy"`` -> Camera of size ``width x height``."""
    s = str(spec).strip()
    parts = s.split(",")
    if len(parts) == 4:
        try:
            fx, fy, cx, cy = (float(v) for v in parts)
        except ValueError:
            raise InLocError(f"intrinsics {s!r}: expected 'fx,fy,cx,cy' numbers or a 3x3 K file") from None
        return Camera(fx, fy, cx, cy, int(width), int(height))
    p = Path(s)
    if not p.is_file():
        raise InLocError("intrinsics: not 'fx,fy,cx,cy' and no such 3x3 K file", p)
    K = imageio.read_matrix(p, (3, 3))
    try:
        return Camera.from_K(K, width, height)
    except InLocError as e:
        raise InLocError(str(e), p) from None


def parse_frame_range(spec: str | None) -> slice | None:
    """``"START:STOP:STEP"`` (each part optional; ``"N"`` = that frame alone) -> slice; None -> None."""
    if spec is None or not str(spec).strip():
        return None
    parts = str(spec).strip().split(":")
    try:
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise InLocError(f"frame range {spec!r}: expected START:STOP:STEP integers") from None
    if len(vals) == 1:
        if vals[0] is None:
            return None
        return slice(vals[0], vals[0] + 1, 1)
    if len(vals) > 3:
        raise InLocError(f"frame range {spec!r}: expected START:STOP:STEP")
    sl = slice(*vals)
    if sl.step is not None and sl.step <= 0:
        raise InLocError(f"frame range {spec!r}: STEP must be positive")
    return sl


def frames_dir(root: str | Path) -> Path:
    """The folder holding the frame files (``root`` or ``root/frames``)."""
    root = Path(root)
    if not root.is_dir():
        raise InLocError("RGB-D frames folder not found", root)
    for d in (root, root / "frames"):
        if d.is_dir() and any(FRAME_RE.match(p.name) for p in d.iterdir()):
            return d
    raise InLocError("no frame-N.color.(jpg|png) files (directly or under frames/)", root)


def list_frames(root: str | Path) -> dict[int, Path]:
    """Frame number -> colour image path, sorted by number."""
    d = frames_dir(root)
    found = {}
    for p in d.iterdir():
        m = FRAME_RE.match(p.name)
        if m:
            n = int(m["n"])
            if n in found:
                raise InLocError(f"frame {n} has two colour images ({found[n].name}, {p.name})", d)
            found[n] = p
    return dict(sorted(found.items()))


def frame_size(root: str | Path) -> tuple[int, int]:
    """(width, height) of the first colour image (header only)."""
    return imageio.image_size(next(iter(list_frames(root).values())))


def select_frames(numbers: list[int], frames: slice | range | None) -> list[int]:
    if frames is None:
        return list(numbers)
    if isinstance(frames, range):
        wanted = set(frames)
        return [n for n in numbers if n in wanted]
    if not isinstance(frames, slice):
        raise InLocError(f"frames must be a slice, a range or None, got {type(frames).__name__}")
    if frames.step is not None and frames.step <= 0:
        raise InLocError(f"frame selection {frames}: step must be positive")
    if not numbers:
        return []
    start = numbers[0] if frames.start is None else frames.start
    stop = numbers[-1] + 1 if frames.stop is None else frames.stop
    return select_frames(numbers, range(start, stop, frames.step or 1))


def _stem(color_path: Path) -> str:
    return color_path.name.split(".")[0]  # frame-000300


def read_frame_pose(path: Path) -> Pose:
    """World -> camera Pose from a camera-to-world ``pose.txt`` (rotation re-orthonormalised)."""
    T = imageio.read_matrix(path)
    if T.shape not in ((4, 4), (3, 4)):
        raise InLocError(f"expected a 4x4 camera-to-world matrix, got {T.shape}", path)
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > MAX_ORTHO_ERROR or np.linalg.det(R) <= 0:
        raise InLocError("pose rotation is not a rotation matrix", path)
    U, _, Vt = np.linalg.svd(R)
    T = T.copy()
    T[:3, :3] = U @ Vt
    try:
        return Pose.from_cam_to_world(T)
    except InLocError as e:
        raise InLocError(str(e), path) from None


# -------------------------------------------------------------------------------------- registration
def register_depth(
    depth_m: np.ndarray, depth_camera: Camera, color_camera: Camera, depth_to_color: Pose | None
) -> np.ndarray:
    """Depth map (metres, <=0/NaN = none) of the depth camera -> HxWx3 COLOUR-camera-frame points
    on the colour pixel grid (NaN = no depth). Z-buffered: the nearest point wins a pixel."""
    depth_m = np.asarray(depth_m, dtype=float)
    if depth_m.shape != (depth_camera.height, depth_camera.width):
        raise InLocError(f"depth is {depth_m.shape[::-1]}, depth camera is {depth_camera.width}x{depth_camera.height}")
    uv_d = depth_camera.pixel_grid().reshape(-1, 2)
    d = depth_m.reshape(-1)
    ok = np.isfinite(d) & (d > 0)
    X = depth_camera.backproject(uv_d[ok], d[ok])
    if depth_to_color is not None:
        X = depth_to_color.transform(X)
    uv, z = color_camera.project(X)
    ui, vi = np.rint(uv[:, 0]), np.rint(uv[:, 1])  # NaN (behind) fails the bounds test
    inb = (z > 0) & (ui >= 0) & (ui < color_camera.width) & (vi >= 0) & (vi < color_camera.height)
    pix = (vi[inb] * color_camera.width + ui[inb]).astype(np.int64)
    z = z[inb]
    order = np.lexsort((z, pix))  # by pixel, then nearest first
    pix_s = pix[order]
    first = np.r_[True, pix_s[1:] != pix_s[:-1]]
    win_pix, win_z = pix_s[first], z[order][first]
    zbuf = np.full(color_camera.width * color_camera.height, np.nan)
    zbuf[win_pix] = win_z
    grid = color_camera.pixel_grid().reshape(-1, 2)
    return color_camera.backproject(grid, zbuf).reshape(color_camera.height, color_camera.width, 3)


def load_depth_m(path: Path, camera: Camera, depth_scale: float) -> np.ndarray:
    d = imageio.read_depth_png(path)
    if d.shape != (camera.height, camera.width):
        raise InLocError(f"depth is {d.shape[1]}x{d.shape[0]}, depth camera is {camera.width}x{camera.height}", path)
    out = d.astype(np.float64) / depth_scale
    out[d == 0] = np.nan
    return out


@dataclass(frozen=True)
class RegisteredDepthXYZ:
    """WORLD XYZ (HxWx3 on the colour grid, NaN = none) of one frame's depth, registered to colour."""

    depth_path: Path
    depth_camera: Camera
    color_camera: Camera
    depth_to_color: Pose | None  # None: depth already in the colour camera (same pixel)
    color_pose: Pose  # world -> colour camera
    depth_scale: float = 1000.0

    def load(self) -> np.ndarray:
        try:
            depth = load_depth_m(self.depth_path, self.depth_camera, self.depth_scale)
        except InLocError as e:
            raise e if e.path else InLocError(str(e), self.depth_path) from None
        if self.depth_to_color is None and self.depth_camera == self.color_camera:
            X = self.color_camera.backproject(self.color_camera.pixel_grid().reshape(-1, 2), depth.reshape(-1))
        else:
            X = register_depth(depth, self.depth_camera, self.color_camera, self.depth_to_color).reshape(-1, 3)
        Xw = (X - self.color_pose.t) @ self.color_pose.R  # R^T (X - t)
        return Xw.reshape(self.color_camera.height, self.color_camera.width, 3).astype(np.float32)


@dataclass(frozen=True)
class FramePoints:
    """A frame as a Scan: its registered, coloured points (world = floor frame)."""

    xyz: RegisteredDepthXYZ
    image_path: Path

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        xyz = self.xyz.load().reshape(-1, 3)
        rgb = imageio.read_rgb(self.image_path).reshape(-1, 3)
        if len(rgb) != len(xyz):
            raise InLocError("colour image size does not match the colour camera", self.image_path)
        ok = np.all(np.isfinite(xyz), axis=1)
        return xyz[ok], rgb[ok]


# ------------------------------------------------------------------------------------------- reader
def read_rgbd_frames(
    root: str | Path,
    frames: slice | range | None,
    color_camera: Camera,
    depth_camera: Camera,
    depth_to_color: Pose | None = None,
    registered: bool = False,
    depth_scale: float = 1000.0,
    floor: str = "scene",
    as_queries: bool = False,
    skip_bad: bool = False,
) -> Dataset:
    """RGB-D frames -> Dataset. Database images carry the COLOUR camera's world -> camera pose
    (``depth_to_color @ depth pose``) and registered world XYZ; each frame is also a Scan named like the
    frame (``frame-000300``). ``registered=True``: depth already in the colour camera (extrinsic ignored).
    ``as_queries=True``: the frames become Queries (colour camera, reference pose) and the database is empty;
    a frame whose pose cannot be read is still a query, without a reference pose.

    Bad frames (unreadable or NaN pose, missing depth) are all found in one pass: an InLocError lists every
    one of them, or, with ``skip_bad``, each is left out with a warning."""
    root = Path(root)
    if color_camera is None or depth_camera is None:
        raise InLocError("RGB-D frames need both colour and depth intrinsics", root)
    if depth_scale <= 0 or not np.isfinite(depth_scale):
        raise InLocError(f"depth_scale must be positive, got {depth_scale}", root)
    all_frames = list_frames(root)
    chosen = select_frames(list(all_frames), frames)
    if not chosen:
        raise InLocError(f"no frames selected by {frames}", root)
    d2c = None if registered else depth_to_color
    if registered and (depth_camera.width, depth_camera.height) != (color_camera.width, color_camera.height):
        raise InLocError("registered depth must have the colour image size", root)
    first = all_frames[chosen[0]]
    if imageio.image_size(first) != (color_camera.width, color_camera.height):
        raise InLocError(
            f"colour image is {imageio.image_size(first)}, colour camera is {color_camera.width}x{color_camera.height}",
            first,
        )
    database: list[DatabaseImage] = []
    queries: list[Query] = []
    scans: dict[str, Scan] = {}
    bad: list[InLocError] = []
    for n in chosen:
        cpath = all_frames[n]
        stem = _stem(cpath)
        try:
            pose_depth = read_frame_pose(cpath.with_name(f"{stem}.pose.txt"))
            pose = pose_depth if d2c is None else d2c @ pose_depth
        except InLocError as e:
            if as_queries:  # the localizer never reads a query's pose
                queries.append(Query(cpath.name, cpath, color_camera, None, floor))
            else:
                bad.append(e)
            continue
        if as_queries:
            queries.append(Query(cpath.name, cpath, color_camera, pose, floor))
            continue
        dpath = cpath.with_name(f"{stem}.depth.png")
        if not dpath.is_file():
            bad.append(InLocError("depth file not found", dpath))
            continue
        src = RegisteredDepthXYZ(
            dpath, color_camera if registered else depth_camera, color_camera, d2c, pose, float(depth_scale)
        )
        database.append(DatabaseImage(cpath.name, cpath, color_camera, pose, floor, stem, src))
        scans[stem] = Scan(stem, floor, FramePoints(src, cpath))
    report_bad(bad, skip_bad, root)
    if database:  # fail early on a wrong depth file rather than deep inside a build
        database[0].xyz_source.load()
    return Dataset(root.name, database, queries, scans, (floor,) if queries else ())
