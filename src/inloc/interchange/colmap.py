"""COLMAP text models (cameras.txt / images.txt / points3D.txt, + rigs.txt / frames.txt of COLMAP >= 3.12)
through pycolmap: one model per floor, no 3D points (InLoc's 3D lives in depth / scans, not tracks)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InLocError
from ..geometry import Camera, Pose
from . import PIXEL_SHIFT, CameraRecord, by_floor


def _pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise InLocError("COLMAP export needs pycolmap: pip install 'inloc[interchange]'") from None
    return pycolmap


def write_colmap(out_dir: str | Path, records: list[CameraRecord]) -> list[Path]:
    """``out_dir/<floor>/`` text models of the posed records; returns the model folders."""
    pc = _pycolmap()
    out = Path(out_dir)
    dirs = []
    for floor, recs in by_floor([r for r in records if r.pose is not None]).items():
        rec = pc.Reconstruction()
        cam_ids: dict[tuple, int] = {}
        for i, r in enumerate(recs, 1):
            if any(c.isspace() for c in r.name):
                raise InLocError(f"image name {r.name!r} contains whitespace: not representable in images.txt")
            c = r.camera
            key = (c.width, c.height, c.fx, c.fy, c.cx, c.cy)
            if key not in cam_ids:
                cam_ids[key] = len(cam_ids) + 1
                rec.add_camera_with_trivial_rig(
                    pc.Camera(
                        model="PINHOLE",
                        width=c.width,
                        height=c.height,
                        camera_id=cam_ids[key],
                        params=[c.fx, c.fy, c.cx + PIXEL_SHIFT, c.cy + PIXEL_SHIFT],
                    )
                )
            q = r.pose.quaternion  # w x y z -> Eigen's x y z w
            pose = pc.Rigid3d(pc.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), np.asarray(r.pose.t, float))
            rec.add_image_with_trivial_frame(pc.Image(name=r.name, camera_id=cam_ids[key], image_id=i), pose)
        d = out / floor
        d.mkdir(parents=True, exist_ok=True)
        rec.write_text(str(d))
        dirs.append(d)
    return dirs


def read_colmap(model_dir: str | Path, floor: str | None = None) -> list[CameraRecord]:
    """The posed images of a COLMAP model folder (text or binary), floor = ``floor`` or the folder name."""
    pc = _pycolmap()
    d = Path(model_dir)
    if not (d / "cameras.txt").is_file() and not (d / "cameras.bin").is_file():
        raise InLocError("not a COLMAP model (no cameras.txt / cameras.bin)", d)
    rec = pc.Reconstruction(str(d))
    out = []
    for _, im in sorted(rec.images.items()):
        cam = rec.cameras[im.camera_id]
        model = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
        p = [float(v) for v in cam.params]
        if model == "PINHOLE":
            fx, fy, cx, cy = p
        elif model == "SIMPLE_PINHOLE":
            fx, cx, cy = p
            fy = fx
        else:
            raise InLocError(
                f"camera {im.camera_id} is {model}: only undistorted PINHOLE / SIMPLE_PINHOLE "
                "are supported (undistort the images first)",
                d,
            )
        T = im.cam_from_world()
        xyzw = np.asarray(T.rotation.quat, float)
        pose = Pose.from_qt(np.r_[xyzw[3], xyzw[:3]], np.asarray(T.translation, float))
        out.append(
            CameraRecord(
                im.name,
                Camera(fx, fy, cx - PIXEL_SHIFT, cy - PIXEL_SHIFT, int(cam.width), int(cam.height)),
                pose,
                floor or d.name,
            )
        )
    return out
