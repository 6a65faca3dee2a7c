"""Intrinsics of a query image that comes with none given: one rule for ``inloc localize`` and ``inloc serve``.

Order: explicit intrinsics (``fx,fy,cx,cy`` or a 3x3 K file) > the EXIF 35 mm-equivalent focal length
(``QueryCameraConfig.use_exif_focal``) > InLoc's iPhone 7 intrinsics scaled to the image. The principal
point is the image centre unless given. The image size is the DISPLAYED size: OpenCV applies the EXIF
orientation when decoding, so a portrait phone photo stored landscape gets the portrait camera.
"""
from __future__ import annotations

import io
from pathlib import Path

from ..config import QueryCameraConfig
from ..errors import InLocError
from ..geometry import Camera

EXIF_IFD = 0x8769          # pointer to the Exif sub-IFD
FOCAL_35MM = 0xA405        # FocalLengthIn35mmFilm (mm), in the Exif sub-IFD
ORIENTATION = 0x0112       # 5..8: stored rotated by 90 degrees
FULL_FRAME_WIDTH_MM = 36.0  # the 35 mm-equivalent focal refers to a 36 mm wide frame (as InLoc's 28/36 * 4032)


def image_header(data: bytes, name: str | Path | None = None) -> tuple[int, int, float | None]:
    """(displayed width, displayed height, EXIF 35 mm focal length or None) from the header only."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
            exif = im.getexif()
    except Exception as e:  # PIL raises many types for a bad header
        raise InLocError(f"cannot read image header ({type(e).__name__}: {e})", name) from None
    if exif.get(ORIENTATION) in (5, 6, 7, 8):
        w, h = h, w
    f35 = exif.get_ifd(EXIF_IFD).get(FOCAL_35MM) if exif else None
    try:
        f35 = float(f35) if f35 else None
    except (TypeError, ValueError):
        f35 = None
    return int(w), int(h), (f35 if f35 and f35 > 0 else None)


def query_camera(width: int, height: int, intrinsics: str | Path | None = None, focal_35mm: float | None = None,
                 cfg: QueryCameraConfig | None = None) -> tuple[Camera, str]:
    """(Camera, where it came from: "given" | "exif" | "default") for a ``width x height`` query."""
    from .inloc_layout import iphone7_camera
    from .rgbd_frames import parse_intrinsics

    cfg = cfg or QueryCameraConfig()
    if intrinsics is not None and str(intrinsics).strip():
        cam = parse_intrinsics(intrinsics, width, height)
        if not (0 <= cam.cx <= width and 0 <= cam.cy <= height):
            raise InLocError(f"intrinsics {intrinsics}: principal point ({cam.cx}, {cam.cy}) is outside the "
                             f"{width}x{height} image (intrinsics for another image size?)")
        return cam, "given"
    if cfg.use_exif_focal and focal_35mm:
        f = focal_35mm / FULL_FRAME_WIDTH_MM * max(width, height)
        return Camera(f, f, (width - 1) / 2, (height - 1) / 2, width, height), "exif"
    return iphone7_camera(width, height), "default"


def camera_for_file(path: str | Path, intrinsics: str | Path | None = None,
                    cfg: QueryCameraConfig | None = None) -> Camera:
    """``query_camera`` of an image file (header read only)."""
    from . import imageio

    p = Path(path)
    w, h = imageio.image_size(p)  # the size ``read_rgb`` decodes (one rule; clear errors for bad files)
    with open(p, "rb") as f:
        head = f.read()
    f35 = image_header(head, p)[2]
    try:
        return query_camera(w, h, intrinsics, f35, cfg)[0]
    except InLocError as e:
        raise e if e.path else InLocError(str(e), p) from None
