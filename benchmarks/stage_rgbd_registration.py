"""Check depth -> colour registration on real RGB-D frames (e.g. 7-Scenes redkitchen).

Variants: 'same-pixel-585' (colour treated as the depth camera, 3D read at the same pixel),
'intrinsics-only' (585 -> 532.57/531.54, no translation), 'kinect' (SEVEN_SCENES_KINECT: t = -(2.3, 0.6, 1.1) cm),
'kinect-opposite' (t = +(2.3, 0.6, 1.1) cm). Figures per variant (medians over frames):
  * edge: median distance (px) from depth discontinuities (on the colour grid) to the nearest Canny edge
    of the colour image;
  * photo: median |grey_i - grey_j| (0-255) when frame i's world XYZ is projected into frame i+gap with the
    colour camera and pose (lower = intrinsics, extrinsic and poses agree);
  * valid: fraction of colour pixels with 3D; ms: load_xyz time.
Usage: python benchmarks/stage_rgbd_registration.py /work/shared/data/7scenes-redkitchen --frames 300:1000:35 --gap 5
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from common import parser
from inloc.datasets import rgbd_frames as rf
from inloc.geometry import Pose, project_points


def grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)


def edge_distance(xyz_cam_z: np.ndarray, rgb: np.ndarray) -> float:
    z = np.nan_to_num(xyz_cam_z, nan=0.0)
    gx, gy = np.gradient(z)
    valid = np.isfinite(xyz_cam_z)
    disc = (np.hypot(gx, gy) > 0.1) & cv2.erode(valid.astype(np.uint8), np.ones((3, 3))).astype(bool)
    edges = cv2.Canny(cv2.GaussianBlur(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), (5, 5), 1.2), 40, 100)
    dist = cv2.distanceTransform((edges == 0).astype(np.uint8), cv2.DIST_L2, 3)
    return float(np.median(dist[disc])) if disc.any() else float("nan")


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("root", type=Path)
    ap.add_argument("--frames", default="300:1000:35")
    ap.add_argument("--gap", type=int, default=5, help="frame number offset of the photometric partner")
    a = ap.parse_args()
    w, h = rf.frame_size(a.root)
    depth_cam = rf.parse_intrinsics(a.root / "camera-intrinsics.txt", w, h)
    kin = rf.SEVEN_SCENES_KINECT
    variants = {
        "same-pixel-585": dict(color_camera=depth_cam, depth_camera=depth_cam, registered=True),
        "intrinsics-only": dict(color_camera=kin.color_camera, depth_camera=depth_cam, depth_to_color=None),
        "kinect": dict(color_camera=kin.color_camera, depth_camera=depth_cam, depth_to_color=kin.depth_to_color),
        "kinect-opposite": dict(
            color_camera=kin.color_camera, depth_camera=depth_cam, depth_to_color=Pose(np.eye(3), -kin.depth_to_color.t)
        ),
    }
    sel = rf.parse_frame_range(a.frames)
    all_frames = rf.list_frames(a.root)
    print(f"{'variant':16s} {'edge px':>8s} {'photo':>7s} {'valid':>6s} {'ms':>6s}  (medians over frames)")
    for vname, kw in variants.items():
        ds = rf.read_rgbd_frames(a.root, sel, **kw)
        edge, photo, valid, ms = [], [], [], []
        for d in ds.database:
            n = int(d.name.split("-")[1].split(".")[0])
            t0 = time.perf_counter()
            xyz = d.load_xyz()
            ms.append(1000 * (time.perf_counter() - t0))
            rgb = d.load_image()
            valid.append(float(np.isfinite(xyz[..., 0]).mean()))
            zc = d.pose.transform(xyz.reshape(-1, 3))[:, 2].reshape(xyz.shape[:2])
            edge.append(edge_distance(zc, rgb))
            if n + a.gap not in all_frames:
                continue
            partner = rf.read_rgbd_frames(a.root, range(n + a.gap, n + a.gap + 1), as_queries=True, **kw).queries[0]
            ok = np.isfinite(xyz[..., 0])
            uv, zz = project_points(partner.pose, partner.camera, xyz[ok])
            inb = np.all((uv >= 0) & (uv <= [w - 1, h - 1]), axis=1) & (zz > 0)
            g_j = grey(partner.load_image())
            vals = map_coordinates(g_j, [uv[inb, 1], uv[inb, 0]], order=1)
            photo.append(float(np.median(np.abs(vals - grey(rgb)[ok][inb]))))
        print(
            f"{vname:16s} {np.median(edge):8.2f} {np.median(photo):7.2f} {np.median(valid):6.3f} "
            f"{np.median(ms):6.1f}  ({len(ds.database)} frames)"
        )


if __name__ == "__main__":
    main()
