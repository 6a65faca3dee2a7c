"""The InLoc dataset layout: reader and writer (one code path for the real data and every export).

Layout (as in ../shared/reference/inloc-parameters.md)::

  database/cutouts/<FLOOR>/<scan>/<scene>_cutout_<scan>_<yaw>_<pitch>.jpg      (+ same name + .mat:
                                                          RGBcut, XYZcut in the SCAN frame, NaN = none)
  database/alignments/<FLOOR>/transformations/<scene>_trans_<scan>.txt    (P_after = lines 8-11)
  database/scans/<FLOOR>/<scene>_scan_<scan>.ptx.mat     ONE cell array ``A`` of per-point columns:
                       A{1..3} = X, Y, Z (scan frame), A{4} intensity, A{5..7} = R, G, B (0-255);
                       MATLAB v5 or v7.3 (HDF5, ``inloc.datasets.matfile``). Also accepted: the same name
                       under ``scans/<FLOOR>/`` and variables ``XYZ`` (Nx3) / ``RGB`` (Nx3) instead of ``A``
                       (what this toolbox wrote before).
  query/iphone7/*.JPG

A scan file that is missing is recorded in ``Dataset.missing_scans``; ``build_database`` refuses to build
with DensePV on unless ``pv.missing_scans = "skip"`` (then it warns, and those candidates score 0).

Optional sidecars written by our writer (absent in the real InLoc data, where defaults apply):
  database/cameras.txt   ``name width height fx fy cx cy``   (default: 60 deg FoV, centred)
  database/poses.txt     ``name qw qx qy qz tx ty tz`` world(floor) -> camera (default: cutout
                         convention of ``panorama.py`` composed with P_after)
  query/cameras.txt      same as database/cameras.txt      (default: iPhone 7 intrinsics, scaled)
  query/reference_poses.txt  results format, floor frame
  query/floors.txt       ``name floor``
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.io

from ..errors import InLocError, report_bad
from ..geometry import Camera, Pose
from . import imageio
from .matfile import load_cell, load_mat, mat_variables
from .model import DatabaseImage, Dataset, Query, Scan
from .panorama import cutout_pose_in_scan
from .results import read_results, write_results

CUTOUT_RE = re.compile(r"^(?P<scene>.+)_cutout_(?P<scan>[^_]+)_(?P<yaw>-?\d+)_(?P<pitch>-?\d+)\.jpg$", re.I)
IPHONE7_SIZE = (4032, 3024)
IPHONE7_FOCAL = 4032 * 28 / 36  # 3136 px: 28 mm equivalent focal length on a 36 mm wide frame
DB_FOV_DEG = 60.0


def iphone7_camera(width: int = IPHONE7_SIZE[0], height: int = IPHONE7_SIZE[1]) -> Camera:
    """InLoc query intrinsics (f = 3136 px at 4032x3024, centred), scaled to the actual image size."""
    fw, fh = IPHONE7_SIZE if width >= height else IPHONE7_SIZE[::-1]  # portrait photos too
    full = Camera(IPHONE7_FOCAL, IPHONE7_FOCAL, (fw - 1) / 2, (fh - 1) / 2, fw, fh)  # centre, (0,0)-pixel convention
    return full if (width, height) == (fw, fh) else full.scaled(width, height)


image_size = imageio.image_size  # (width, height) as read_rgb returns it: EXIF orientation applied


# -------------------------------------------------------------------------------------- .mat files
def read_mat(path: Path) -> dict:
    """Variables of a v5 or v7.3 .mat file (InLocError naming the file when missing / unreadable)."""
    return load_mat(path)


def _to_floor(xyz: np.ndarray, P_after: np.ndarray) -> np.ndarray:
    return (xyz.reshape(-1, 3) @ P_after[:3, :3].T + P_after[:3, 3]).reshape(xyz.shape)


@dataclass(frozen=True)
class MatCutoutXYZ:
    """XYZcut of a cutout .mat, transformed scan -> floor with P_after."""

    path: Path
    P_after: np.ndarray

    def load(self) -> np.ndarray:
        m = read_mat(self.path)
        if "XYZcut" not in m:
            raise InLocError("no variable 'XYZcut'", self.path)
        xyz = np.asarray(m["XYZcut"], dtype=np.float32)
        if xyz.ndim != 3 or xyz.shape[2] != 3:
            raise InLocError(f"XYZcut must be HxWx3, got {xyz.shape}", self.path)
        return _to_floor(xyz, self.P_after).astype(np.float32)


SCAN_COLUMNS = [0, 1, 2, 4, 5, 6]  # A{1..3} = XYZ, A{5..7} = RGB (0-based; A{4}, intensity, unused)


def read_scan_mat(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(Nx3 float32 XYZ in the SCAN frame, Nx3 uint8 RGB) of a scan ``.ptx.mat``: the authors' cell ``A``
    (v5 or v7.3) or, from older exports, variables ``XYZ`` / ``RGB``. Points with a non-finite coordinate
    and PTX "no return" points (exactly 0, 0, 0: the scanner's own centre) are dropped."""
    names = mat_variables(path)
    if "A" in names:
        cols = load_cell(path, "A", SCAN_COLUMNS)
        n = len(cols[0])
        if any(len(c) != n for c in cols):
            raise InLocError(f"cell A: columns A{{1..3}}, A{{5..7}} differ in length {[len(c) for c in cols]}", path)
        xyz = np.stack(cols[:3], axis=1).astype(np.float32)
        rgb = np.stack(cols[3:], axis=1)
    elif "XYZ" in names and "RGB" in names:
        m = load_mat(path, ["XYZ", "RGB"])
        xyz = np.asarray(m["XYZ"], dtype=np.float32).reshape(-1, 3)
        rgb = np.asarray(m["RGB"]).reshape(-1, 3)
        if len(rgb) != len(xyz):
            raise InLocError(f"XYZ has {len(xyz)} points but RGB {len(rgb)}", path)
    else:
        raise InLocError(
            f"scan .mat needs a cell array 'A' (A{{1..3}} XYZ, A{{5..7}} RGB) or variables "
            f"'XYZ' and 'RGB'; it has {names}",
            path,
        )
    if rgb.dtype != np.uint8:  # doubles 0-255 (authors) or 0-1
        rgb = np.asarray(rgb, np.float64)
        scale = 255.0 if rgb.size and np.nanmax(rgb) <= 1.0 else 1.0
        rgb = np.clip(np.nan_to_num(rgb * scale) + 0.5, 0, 255).astype(np.uint8)
    ok = np.all(np.isfinite(xyz), axis=1) & np.any(xyz != 0, axis=1)
    return xyz[ok], rgb[ok]


def write_scan_mat(path: Path, xyz_scan: np.ndarray, rgb: np.ndarray) -> None:
    """A scan ``.ptx.mat`` in the authors' format: one 1x7 cell ``A`` of N x 1 columns (MATLAB v5,
    uncompressed: scans are large and zlib would dominate the write). XYZ and intensity as single,
    RGB as uint8 (MATLAB's ``[A{1},A{2},A{3}]`` reads any numeric class); intensity = grey level / 255."""
    xyz = np.asarray(xyz_scan, np.float32).reshape(-1, 3)
    col = np.asarray(rgb, np.uint8).reshape(-1, 3)
    if len(col) != len(xyz):
        raise InLocError(f"scan: {len(xyz)} points but {len(col)} colours", path)
    inten = (col.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0
    A = np.empty((1, 7), dtype=object)
    for k, c in enumerate([xyz[:, 0], xyz[:, 1], xyz[:, 2], inten, col[:, 0], col[:, 1], col[:, 2]]):
        A[0, k] = np.ascontiguousarray(c).reshape(-1, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.atomic_path(path) as tmp, open(tmp, "wb") as fh:
        scipy.io.savemat(fh, {"A": A}, do_compression=False)


@dataclass(frozen=True)
class MatScanPoints:
    """A scan point cloud ``.ptx.mat`` (see ``read_scan_mat``), transformed to the floor frame."""

    path: Path
    P_after: np.ndarray

    def check(self) -> None:
        """Cheap readability check (variable headers only): InLocError naming the file."""
        names = mat_variables(self.path)
        if "A" not in names and not {"XYZ", "RGB"} <= set(names):
            raise InLocError(
                f"scan .mat needs a cell array 'A' or variables 'XYZ' and 'RGB'; it has {names}", self.path
            )

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        xyz, rgb = read_scan_mat(self.path)
        return _to_floor(xyz, self.P_after).astype(np.float32), rgb


def scan_path(root: Path, floor: str, scene: str, scan_id: str) -> Path:
    """Where the scan's point cloud is: ``database/scans/`` (the release), else ``scans/`` (older
    exports); the ``database/scans/`` path when neither exists (for the error message)."""
    name = f"{scene}_scan_{scan_id}.ptx.mat"
    new, old = root / "database" / "scans" / floor / name, root / "scans" / floor / name
    return old if (not new.is_file() and old.is_file()) else new


def read_alignment(path: Path) -> np.ndarray:
    """P_after (4x4 scan -> floor) = lines 8-11 (1-based) of an InLoc transformation file."""
    if not path.is_file():
        raise InLocError("alignment file not found", path)
    lines = path.read_text().splitlines()
    try:
        P = np.array([[float(v) for v in lines[i].split()] for i in range(7, 11)])
    except (IndexError, ValueError):
        raise InLocError("expected P_after as 4 rows of 4 numbers on lines 8-11", path) from None
    if P.shape != (4, 4) or not np.all(np.isfinite(P)):
        raise InLocError(f"P_after must be a finite 4x4 matrix, got {P.shape}", path)
    return P


def _read_cameras(path: Path) -> dict[str, Camera]:
    cams = {}
    if path.is_file():
        for ln, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip() or line.startswith("#"):
                continue
            p = line.split()
            if len(p) != 7:
                raise InLocError(f"line {ln}: expected 'name width height fx fy cx cy'", path)
            try:
                cams[p[0]] = Camera(float(p[3]), float(p[4]), float(p[5]), float(p[6]), int(p[1]), int(p[2]))
            except (ValueError, InLocError) as e:
                raise InLocError(f"line {ln}: {e}", path) from None
    return cams


def _write_cameras(path: Path, cams: dict[str, Camera]) -> None:
    # float(): numpy scalars repr as 'np.float64(...)' (numpy >= 2), which the reader cannot parse
    imageio.write_text(
        path,
        "".join(
            f"{n} {c.width} {c.height} {float(c.fx)!r} {float(c.fy)!r} {float(c.cx)!r} {float(c.cy)!r}\n"
            for n, c in cams.items()
        ),
    )


def _read_floors(path: Path) -> dict[str, str]:
    if not path.is_file():
        return {}
    return dict(line.split()[:2] for line in path.read_text().splitlines() if line.strip())


# ------------------------------------------------------------------------------------------ reader
def read_inloc_layout(
    root: str | Path, query_camera: Camera | None = None, query_dir: str = "query/iphone7", skip_bad: bool = False
) -> Dataset:
    """Read an InLoc-layout folder (real InLoc data or one written by ``InLocWriter``).

    Bad database inputs (a cutout name out of pattern, a missing .mat, an unreadable image header, a
    missing or broken alignment) are all found in one pass: an InLocError lists every one, or, with
    ``skip_bad``, each is left out with a warning. A query image that cannot be read is kept as a query
    with its ``problem`` (it fails alone when localized)."""
    root = Path(root)
    cut_root = root / "database" / "cutouts"
    if not cut_root.is_dir():
        raise InLocError("not an InLoc layout: missing database/cutouts/", root)
    db_cams = _read_cameras(root / "database" / "cameras.txt")
    db_poses = read_results(root / "database" / "poses.txt") if (root / "database/poses.txt").is_file() else {}
    database: list[DatabaseImage] = []
    scans: dict[str, Scan] = {}
    bad: list[InLocError] = []
    missing: dict[str, Path] = {}
    for floor_dir in sorted(p for p in cut_root.iterdir() if p.is_dir()):
        floor = floor_dir.name
        for scan_dir in sorted(p for p in floor_dir.iterdir() if p.is_dir()):
            jpgs = sorted(scan_dir.glob("*.jpg")) + sorted(scan_dir.glob("*.JPG"))
            named = [(j, CUTOUT_RE.match(j.name)) for j in jpgs]
            bad += [
                InLocError("cutout name does not match <scene>_cutout_<scan>_<yaw>_<pitch>.jpg", j)
                for j, m in named
                if not m
            ]
            named = [(j, m) for j, m in named if m]
            if not named:
                continue
            scene, scan_id = named[0][1]["scene"], named[0][1]["scan"]
            try:
                P = read_alignment(
                    root / "database/alignments" / floor / "transformations" / f"{scene}_trans_{scan_id}.txt"
                )
            except InLocError as e:
                bad.append(InLocError(f"{e} (needed by the {len(named)} cutouts of scan {floor}/{scan_id})"))
                continue
            scan_key = f"{floor}/{scan_id}"
            ptx = scan_path(root, floor, scene, scan_id)
            if ptx.is_file():
                scans[scan_key] = Scan(scan_key, floor, MatScanPoints(ptx, P), P)
            else:
                missing[scan_key] = ptx
            floor_to_scan = Pose(P[:3, :3], P[:3, 3]).inverse()
            for jpg, m in named:
                name = str(jpg.relative_to(cut_root))
                mat = jpg.with_name(jpg.name + ".mat")
                if not mat.is_file():
                    bad.append(InLocError("cutout 3D file (.jpg.mat with XYZcut) not found", mat))
                    continue
                try:
                    cam = db_cams.get(name) or Camera.from_fov(*image_size(jpg), DB_FOV_DEG)
                except InLocError as e:
                    bad.append(e)
                    continue
                pose = db_poses.get(name) or cutout_pose_in_scan(int(m["yaw"]), int(m["pitch"])) @ floor_to_scan
                database.append(DatabaseImage(name, jpg, cam, pose, floor, scan_key, MatCutoutXYZ(mat, P)))
    report_bad(bad, skip_bad, root)
    if not database:
        raise InLocError("no cutouts found under database/cutouts/<FLOOR>/<scan>/", root)
    queries = _read_queries(root, query_camera, query_dir)
    floors_q = sorted({q.floor for q in queries if q.floor})
    return Dataset(root.name, database, queries, scans, tuple(floors_q), missing)


def _read_queries(root: Path, query_camera: Camera | None, query_dir: str) -> list[Query]:
    qdir = root / query_dir
    if not qdir.is_dir():
        return []
    cams = _read_cameras(root / "query" / "cameras.txt")
    ref_path = root / "query" / "reference_poses.txt"
    refs = read_results(ref_path) if ref_path.is_file() else {}
    floors = _read_floors(root / "query" / "floors.txt")
    out = []
    for p in sorted(qdir.iterdir()):
        if p.suffix.lower() not in (".jpg", ".jpeg", ".png"):
            continue
        name = p.name
        try:  # an unreadable query image fails alone when localized (Query.problem), not the whole layout
            cam, problem = query_camera or cams.get(name) or iphone7_camera(*image_size(p)), None
        except InLocError as e:
            cam, problem = None, str(e)
        out.append(Query(name, p, cam, refs.get(name), floors.get(name), problem))
    return out


# ------------------------------------------------------------------------------------------ writer
class InLocWriter:
    """Writes the InLoc layout into a staging folder; ``close()`` renames it onto ``root`` so the
    output is complete or absent. Use as a context manager."""

    def __init__(self, root: str | Path, overwrite: bool = False) -> None:
        self.root = Path(root)
        if self.root.exists() and not overwrite:
            raise InLocError("output folder exists (pass overwrite=True to replace it)", self.root)
        self.root.parent.mkdir(parents=True, exist_ok=True)
        self.stage = Path(tempfile.mkdtemp(prefix=f".{self.root.name}.", dir=str(self.root.parent)))
        self.db_cams: dict[str, Camera] = {}
        self.db_poses: dict[str, Pose] = {}
        self.q_cams: dict[str, Camera] = {}
        self.q_poses: dict[str, Pose] = {}
        self.q_floors: dict[str, str] = {}
        self.alignments: dict[tuple[str, str], np.ndarray] = {}

    def __enter__(self) -> "InLocWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            shutil.rmtree(self.stage, ignore_errors=True)

    def add_scan(
        self,
        floor: str,
        scene: str,
        scan_id: str,
        P_after: np.ndarray,
        xyz_scan: np.ndarray | None = None,
        rgb: np.ndarray | None = None,
    ) -> None:
        """Alignment (scan -> floor) and optionally the scan's point cloud in the scan frame."""
        P = np.asarray(P_after, dtype=float)
        self.alignments[(floor, scan_id)] = P
        d = self.stage / "database/alignments" / floor / "transformations"
        d.mkdir(parents=True, exist_ok=True)
        fmt = lambda M: "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in M)  # noqa: E731
        (d / f"{scene}_trans_{scan_id}.txt").write_text("P_before\n" + fmt(P) + "\nP_after\n" + fmt(P))
        if xyz_scan is not None:
            write_scan_mat(self.stage / "database/scans" / floor / f"{scene}_scan_{scan_id}.ptx.mat", xyz_scan, rgb)

    def add_cutout(
        self,
        floor: str,
        scene: str,
        scan_id: str,
        yaw: int,
        pitch: int,
        rgb: np.ndarray,
        xyz_scan: np.ndarray,
        camera: Camera,
        pose_floor: Pose,
    ) -> str:
        """One database view; ``xyz_scan`` in the scan frame (NaN = none). Returns its name."""
        if (floor, scan_id) not in self.alignments:
            raise InLocError(f"add_scan({floor!r}, ..., {scan_id!r}) must come before its cutouts")
        if xyz_scan.shape != (camera.height, camera.width, 3) or rgb.shape != xyz_scan.shape:
            raise InLocError(f"cutout RGB {rgb.shape} / XYZ {xyz_scan.shape} do not match the camera")
        fname = f"{scene}_cutout_{scan_id}_{int(yaw)}_{int(pitch)}.jpg"
        path = self.stage / "database/cutouts" / floor / scan_id / fname
        imageio.write_rgb(path, rgb, quality=95)
        scipy.io.savemat(
            str(path) + ".mat",
            {"RGBcut": np.asarray(rgb, np.uint8), "XYZcut": np.asarray(xyz_scan, np.float32)},
            do_compression=True,
        )
        name = f"{floor}/{scan_id}/{fname}"
        self.db_cams[name], self.db_poses[name] = camera, pose_floor
        return name

    def add_query(
        self,
        name: str,
        rgb: np.ndarray | None,
        camera: Camera,
        pose: Pose | None = None,
        floor: str | None = None,
        src_path: Path | None = None,
    ) -> None:
        path = self.stage / "query/iphone7" / name
        if src_path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src_path, path)
        else:
            imageio.write_rgb(path, rgb, quality=90)
        self.q_cams[name] = camera
        if pose is not None:
            self.q_poses[name] = pose
        if floor is not None:
            self.q_floors[name] = floor

    def close(self) -> Path:
        _write_cameras(self.stage / "database/cameras.txt", self.db_cams)
        write_results(self.stage / "database/poses.txt", self.db_poses)
        if self.q_cams:
            _write_cameras(self.stage / "query/cameras.txt", self.q_cams)
            write_results(self.stage / "query/reference_poses.txt", self.q_poses)
            imageio.write_text(self.stage / "query/floors.txt", "".join(f"{n} {f}\n" for n, f in self.q_floors.items()))
        if self.root.exists():
            shutil.rmtree(self.root)
        os.replace(self.stage, self.root)
        return self.root


def export_dataset(dataset: Dataset, out: str | Path, overwrite: bool = False) -> Path:
    """Write any in-memory Dataset (e.g. RGB-D frames) as an InLoc layout. Each database image becomes
    a 'cutout' of its scan (the yaw slot of its name numbers the views of that scan; the pose
    comes from the sidecar); XYZ is stored in the scan frame."""
    with InLocWriter(out, overwrite=overwrite) as w:
        done_scans: dict[tuple[str, str], int] = {}  # scan -> views written (the 'yaw' slot of the name)
        for i, d in enumerate(dataset.database):
            scan_id = re.sub(r"[^A-Za-z0-9]", "", d.scan or f"{i:06d}") or f"{i:06d}"
            scan = dataset.scans.get(d.scan) if d.scan else None
            P = scan.scan_to_floor if scan is not None else np.eye(4)
            if (d.floor, scan_id) not in done_scans:
                pts = scan.points.load() if scan is not None else (None, None)
                xyz_s = None if pts[0] is None else (pts[0] - P[:3, 3]) @ P[:3, :3]
                w.add_scan(d.floor, d.floor, scan_id, P, xyz_s, pts[1])
                done_scans[(d.floor, scan_id)] = 0
            k = done_scans[(d.floor, scan_id)]
            done_scans[(d.floor, scan_id)] = k + 1
            xyz = d.load_xyz()
            xyz_s = ((xyz.reshape(-1, 3) - P[:3, 3]) @ P[:3, :3]).reshape(xyz.shape)
            w.add_cutout(d.floor, d.floor, scan_id, k, 0, d.load_image(), xyz_s.astype(np.float32), d.camera, d.pose)
        for q in dataset.queries:
            w.add_query(Path(q.name).name, None, q.camera, q.pose, q.floor, src_path=q.image_path)
    return Path(out)
