"""kapture datasets (https://github.com/naver/kapture, format 1.1) through the ``kapture`` package.

Writer: ``sensors/sensors.txt`` (one PINHOLE camera per distinct intrinsics), ``trajectories.txt``
(world -> camera), ``records_camera.txt`` with the images linked or copied under ``records_data/``, and
with depth: a ``depth`` sensor per camera (same intrinsics and pose: registered), ``records_depth.txt``
and ``.depth`` files (float32 z-depth in metres, 0 = none, as the format specifies). One kapture per floor.

Reader (a dataset source for ``inloc build``, kind ``kapture``; and queries for ``inloc localize``): every
camera record with a pose is a database image when a depth record shares its timestamp; the depth map is
back-projected with the depth sensor's intrinsics and pose (rigs are flattened first) and registered into
the colour camera when the two sensors differ. Each database image is its own scan for DensePV (as RGB-D
frames are). ROOT is one kapture (floor = the spec's floor) or a folder of kaptures (floor = subfolder).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..datasets.model import DatabaseImage, Dataset, Query, Scan
from ..errors import InLocError
from ..geometry import Camera, Pose
from . import PIXEL_SHIFT, CameraRecord, by_floor


def _kapture():
    try:
        import kapture
        import kapture.io.csv as kcsv
        import kapture.io.records as krec
    except ImportError:
        raise InLocError("kapture support needs the kapture package: pip install 'inloc[interchange]'") from None
    return kapture, kcsv, krec


def is_kapture(root: str | Path) -> bool:
    return (Path(root) / "sensors" / "sensors.txt").is_file()


def kapture_roots(root: str | Path) -> dict[str, Path] | None:
    """{floor: kapture folder} of ROOT (None = ROOT is one kapture), or InLocError when it holds none."""
    root = Path(root)
    if is_kapture(root):
        return None
    subs = {p.name: p for p in sorted(root.iterdir()) if p.is_dir() and is_kapture(p)} if root.is_dir() else {}
    if not subs:
        raise InLocError("not a kapture dataset (no sensors/sensors.txt, directly or in subfolders)", root)
    return subs


# ------------------------------------------------------------------------------------------- writer
def write_kapture(out_dir: str | Path, records: list[CameraRecord], images: str = "link") -> list[Path]:
    """``out_dir/<floor>/`` kaptures of the posed records. ``images``: "link" (symlinks), "copy" or "none"
    (records_camera names the files; put them under records_data/ yourself). Depth maps are written for
    records with a ``depth`` loader. Returns the kapture folders."""
    kapture, kcsv, krec = _kapture()
    if images not in ("link", "copy", "none"):
        raise InLocError(f"images must be 'link', 'copy' or 'none', got {images!r}")
    dirs = []
    for floor, recs in by_floor([r for r in records if r.pose is not None]).items():
        root = Path(out_dir) / floor
        data = root / "sensors" / "records_data"
        sensors, traj = kapture.Sensors(), kapture.Trajectories()
        rec_cam, rec_depth = kapture.RecordsCamera(), kapture.RecordsDepth()
        cam_ids: dict[tuple, str] = {}
        for ts, r in enumerate(recs):
            if "," in r.name:
                raise InLocError(f"image name {r.name!r} contains a comma: not representable in kapture")
            c = r.camera
            key = (c.width, c.height, c.fx, c.fy, c.cx, c.cy)
            if key not in cam_ids:
                cam_ids[key] = f"cam{len(cam_ids):02d}"
                params = [c.width, c.height, c.fx, c.fy, c.cx + PIXEL_SHIFT, c.cy + PIXEL_SHIFT]
                sensors[cam_ids[key]] = kapture.Camera(kapture.CameraType.PINHOLE, params, name=floor)
                if r.depth is not None:
                    sensors[cam_ids[key] + "_depth"] = kapture.Camera(
                        kapture.CameraType.PINHOLE, params, name=floor, sensor_type="depth"
                    )
            sid = cam_ids[key]
            pose = kapture.PoseTransform(r=list(r.pose.quaternion), t=list(r.pose.t))
            traj[ts, sid] = pose
            rec_cam[ts, sid] = r.name
            if images != "none" and r.image_path is not None:
                dst = data / r.name
                dst.parent.mkdir(parents=True, exist_ok=True)
                if dst.exists() or dst.is_symlink():
                    dst.unlink()
                if images == "link":
                    os.symlink(Path(r.image_path).resolve(), dst)
                else:
                    shutil.copyfile(r.image_path, dst)
            if r.depth is not None:
                z = np.asarray(r.depth(), np.float32)
                if z.shape != (c.height, c.width):
                    raise InLocError(f"{r.name}: depth is {z.shape}, camera is {c.height}x{c.width}")
                z = np.where(np.isfinite(z) & (z > 0), z, 0).astype(np.float32)
                dname = r.name + ".depth"
                (data / dname).parent.mkdir(parents=True, exist_ok=True)
                krec.depth_map_to_file(str(data / dname), z)
                traj[ts, sid + "_depth"] = pose
                rec_depth[ts, sid + "_depth"] = dname
        kd = kapture.Kapture(
            sensors=sensors,
            trajectories=traj,
            records_camera=rec_cam,
            records_depth=rec_depth if len(rec_depth) else None,
        )
        kcsv.kapture_to_dir(str(root), kd)
        dirs.append(root)
    return dirs


# ------------------------------------------------------------------------------------------- reader
def _camera(sensor, where: Path) -> Camera:
    model = sensor.camera_type.name
    p = [float(v) for v in sensor.camera_params]
    if model == "PINHOLE":
        w, h, fx, fy, cx, cy = p
    elif model == "SIMPLE_PINHOLE":
        w, h, fx, cx, cy = p
        fy = fx
    else:
        raise InLocError(
            f"sensor model {model}: only undistorted PINHOLE / SIMPLE_PINHOLE are supported "
            "(undistort the images first)",
            where,
        )
    return Camera(fx, fy, cx - PIXEL_SHIFT, cy - PIXEL_SHIFT, int(w), int(h))


def _pose(p, where: Path) -> Pose:
    if p is None or p.r is None or p.t is None:
        raise InLocError("a trajectory entry has no rotation or translation", where)
    return Pose.from_qt(np.asarray(p.r_raw, float), np.asarray(p.t_raw, float).reshape(-1))


@dataclass(frozen=True)
class KaptureDepthXYZ:
    """WORLD XYZ (HxWx3 on the colour grid, NaN = none) of a kapture depth map (float32 metres, z)."""

    depth_path: Path
    depth_camera: Camera
    depth_pose: Pose  # world -> depth sensor
    color_camera: Camera
    color_pose: Pose  # world -> colour camera

    def load(self) -> np.ndarray:
        from ..datasets.rgbd_frames import register_depth

        _, _, krec = _kapture()
        if not self.depth_path.is_file():
            raise InLocError("depth map not found", self.depth_path)
        dc, cc = self.depth_camera, self.color_camera
        n = self.depth_path.stat().st_size // 4
        if n != dc.width * dc.height:
            raise InLocError(f"depth map has {n} floats, sensor is {dc.width}x{dc.height}", self.depth_path)
        z = np.asarray(krec.depth_map_from_file(str(self.depth_path), (dc.width, dc.height)), np.float64)
        z[~(np.isfinite(z) & (z > 0))] = np.nan
        d2c = self.color_pose @ self.depth_pose.inverse()
        if dc == cc and np.allclose(d2c.matrix(), np.eye(4), atol=1e-9):  # registered: same pixel, same ray
            X = cc.backproject(cc.pixel_grid().reshape(-1, 2), z.reshape(-1))
        else:
            X = register_depth(z, dc, cc, d2c).reshape(-1, 3)
        Xw = (X - self.color_pose.t) @ self.color_pose.R  # R^T (X - t)
        return Xw.reshape(cc.height, cc.width, 3).astype(np.float32)


def _read_one(root: Path, floor: str, as_queries: bool) -> tuple[list, list, dict]:
    from ..datasets.rgbd_frames import FramePoints

    kapture, kcsv, _ = _kapture()
    try:
        kd = kcsv.kapture_from_dir(str(root))
    except Exception as e:  # the package raises many types for malformed files
        raise InLocError(f"cannot read kapture ({type(e).__name__}: {e})", root) from None
    if kd.records_camera is None or not len(kd.records_camera):
        raise InLocError("kapture has no records_camera.txt entries", root)
    traj = kd.trajectories
    if traj is not None and kd.rigs is not None and len(kd.rigs):
        kapture.rigs_remove_inplace(traj, kd.rigs)
    data = root / "sensors" / "records_data"
    depth_at: dict[int, list[tuple[str, str]]] = {}
    if kd.records_depth is not None:
        for ts, sid, path in kapture.flatten(kd.records_depth):
            depth_at.setdefault(ts, []).append((sid, path))
    db, queries, scans = [], [], {}
    for ts, sid, path in sorted(kapture.flatten(kd.records_camera)):
        if Path(path).is_absolute() or ".." in Path(path).parts:
            raise InLocError(f"record path {path!r} leaves records_data/", root)
        cam = _camera(kd.sensors[sid], root)
        pose = _pose(traj[ts, sid], root) if traj is not None and (ts, sid) in traj else None
        img = data / path
        if as_queries:
            queries.append(Query(path, img, cam, pose, floor))
            continue
        if pose is None:
            continue  # an unposed image cannot be a database image
        depths = depth_at.get(ts, [])
        if len(depths) != 1:
            raise InLocError(
                f"camera record {path} (timestamp {ts}) needs exactly one depth record at its "
                f"timestamp, found {len(depths)}",
                root,
            )
        did, dpath = depths[0]
        dpose = _pose(traj[ts, did], root) if (ts, did) in traj else pose  # no pose: registered to the camera
        src = KaptureDepthXYZ(data / dpath, _camera(kd.sensors[did], root), dpose, cam, pose)
        stem = path
        db.append(DatabaseImage(path, img, cam, pose, floor, stem, src))
        scans[stem] = Scan(stem, floor, FramePoints(src, img))
    return db, queries, scans


def read_kapture(root: str | Path, floor: str = "scene", as_queries: bool = False) -> Dataset:
    """A kapture dataset (one, or a folder of them: one per floor) -> Dataset (see the module doc)."""
    root = Path(root)
    roots = kapture_roots(root) or {floor: root}
    db, queries, scans = [], [], {}
    for fl, r in roots.items():
        d, q, s = _read_one(r, fl, as_queries)
        db += d
        queries += q
        scans.update(s)
    if not as_queries and not db:
        raise InLocError("kapture has no posed camera records with depth (a database needs both)", root)
    if db:
        db[0].xyz_source.load()  # fail early on a wrong depth file rather than deep inside a build
    return Dataset(root.name, db, queries, scans, tuple(sorted({q.floor for q in queries})))


def read_kapture_records(root: str | Path, floor: str = "scene") -> list[CameraRecord]:
    """Every camera record with a pose, as CameraRecords (round trips, reference poses)."""
    ds = read_kapture(root, floor, as_queries=True)
    return [CameraRecord(q.name, q.camera, q.pose, q.floor, q.image_path) for q in ds.queries if q.pose is not None]
