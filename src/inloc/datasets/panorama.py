"""Equirectangular RGBD panorama -> perspective cutouts with per-pixel 3D (InLoc's database views).

Panorama convention (scan frame, z up): pixel (u, v) of a W x H panorama has longitude
``lon = 2*pi*(u + 0.5)/W - pi`` and latitude ``lat = pi/2 - pi*(v + 0.5)/H``; its bearing is
``(cos lat cos lon, cos lat sin lon, sin lat)``.

Cutout orientation (as in the InLoc code): the scan -> camera rotation ``R0 = [[0,1,0],[0,0,-1],[-1,0,0]]``
(yaw 0 looks along -x of the scan, image up = scan +z), then yaw about the camera's vertical axis and
pitch about its horizontal axis: ``R = Rx(-pitch) @ Ry(yaw) @ R0`` (positive pitch looks up).
The cutout camera sits at the scan origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InLocError
from ..geometry import Camera, Pose

R_SCAN_TO_PANO = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
DEFAULT_YAWS = tuple(range(0, 360, 30))
DEFAULT_PITCHES = (-30, 0, 30)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def cutout_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Scan -> cutout-camera rotation for a given yaw and pitch (degrees)."""
    return _rx(np.deg2rad(-pitch_deg)) @ _ry(np.deg2rad(yaw_deg)) @ R_SCAN_TO_PANO


def cutout_pose_in_scan(yaw_deg: float, pitch_deg: float) -> Pose:
    """Scan-frame -> camera pose of a cutout (camera at the scan origin)."""
    return Pose(cutout_rotation(yaw_deg, pitch_deg), np.zeros(3))


def cutout_camera(width: int = 1600, height: int = 1200, fov_deg: float = 60.0) -> Camera:
    return Camera.from_fov(width, height, fov_deg)


def bearings_to_pano_pixels(d: np.ndarray, pano_w: int, pano_h: int) -> np.ndarray:
    """Unit bearings (...x3, scan frame) -> float panorama pixel coordinates (...x2)."""
    lon = np.arctan2(d[..., 1], d[..., 0])
    lat = np.arcsin(np.clip(d[..., 2], -1, 1))
    u = (lon + np.pi) * pano_w / (2 * np.pi) - 0.5
    v = (np.pi / 2 - lat) * pano_h / np.pi - 0.5
    return np.stack([u, v], axis=-1)


def pano_bearings(pano_w: int, pano_h: int) -> np.ndarray:
    """HxWx3 unit bearings (scan frame) of every panorama pixel."""
    u, v = np.meshgrid(np.arange(pano_w) + 0.5, np.arange(pano_h) + 0.5)
    lon = 2 * np.pi * u / pano_w - np.pi
    lat = np.pi / 2 - np.pi * v / pano_h
    return np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=-1)


@dataclass(frozen=True)
class Cutout:
    yaw: int
    pitch: int
    camera: Camera
    pose_in_scan: Pose  # scan -> camera
    rgb: np.ndarray  # HxWx3 uint8
    xyz: np.ndarray  # HxWx3 float32 in the SCAN frame, NaN = no point


def make_cutout(rgb_pano: np.ndarray, xyz_pano: np.ndarray, yaw: float, pitch: float, camera: Camera) -> Cutout:
    """One perspective cutout. RGB is sampled bilinearly, XYZ by nearest neighbour (no blending
    across depth edges)."""
    R = cutout_rotation(yaw, pitch)
    rays = camera.bearings(camera.pixel_grid().reshape(-1, 2)) @ R  # R^T d_cam, row form
    uv = bearings_to_pano_pixels(rays, rgb_pano.shape[1], rgb_pano.shape[0]).astype(np.float32)
    mx = uv[:, 0].reshape(camera.height, camera.width)
    my = uv[:, 1].reshape(camera.height, camera.width)
    rgb = cv2.remap(rgb_pano, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    xyz = cv2.remap(xyz_pano.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_WRAP)
    return Cutout(int(yaw), int(pitch), camera, Pose(R, np.zeros(3)), rgb, xyz)


def panorama_to_cutouts(
    rgb_pano: np.ndarray,
    depth_or_xyz: np.ndarray,
    camera: Camera | None = None,
    yaws: tuple[float, ...] = DEFAULT_YAWS,
    pitches: tuple[float, ...] = DEFAULT_PITCHES,
) -> list[Cutout]:
    """Equirectangular RGB (HxWx3) + range along the ray (HxW, metres; <=0/NaN = none) or XYZ
    (HxWx3, scan frame) -> cutouts (default: the paper's 36 views of 60 deg FoV at 1600x1200)."""
    rgb_pano = np.asarray(rgb_pano)
    if rgb_pano.ndim != 3 or rgb_pano.shape[2] != 3:
        raise InLocError(f"panorama RGB must be HxWx3, got {rgb_pano.shape}")
    h, w = rgb_pano.shape[:2]
    if w != 2 * h:
        raise InLocError(f"equirectangular panorama must be 2:1, got {w}x{h}")
    geo = np.asarray(depth_or_xyz, dtype=np.float32)
    if geo.shape == (h, w):
        rng = np.where(np.isfinite(geo) & (geo > 0), geo, np.nan)
        xyz = pano_bearings(w, h).astype(np.float32) * rng[..., None]
    elif geo.shape == (h, w, 3):
        xyz = geo
    else:
        raise InLocError(f"panorama depth/XYZ shape {geo.shape} does not match RGB {rgb_pano.shape}")
    camera = camera or cutout_camera()
    return [make_cutout(rgb_pano, xyz, yaw, pitch, camera) for pitch in pitches for yaw in yaws]
