"""Intrinsics of a query image that comes with none given: one rule for ``inloc localize`` and ``inloc serve``.

Order: explicit intrinsics (``fx,fy,cx,cy`` or a 3x3 K file) > the EXIF 35 mm-equivalent focal length
(``QueryCameraConfig.use_exif_focal``) > InLoc's iPhone 7 intrinsics scaled to the image. The principal
point is the image centre unless given. The image size is the DISPLAYED size: OpenCV applies the EXIF
orientation when decoding, so a portrait phone photo stored landscape gets the portrait camera.

Every camera is checked for plausibility (``check_intrinsics``, issue 26): the field of view across the long
side within ``QueryCameraConfig.min_fov_deg .. max_fov_deg``, ``fx / fy`` within ``max_focal_aspect`` and the
principal point inside the image. Given intrinsics that fail answer an error; an implausible EXIF focal
length is ignored (the default applies). ``inloc serve`` parses its ``intrinsics`` field with
``parse_intrinsics_values`` (numbers only: it never opens a file named by a request).
"""

from __future__ import annotations

import io
import math
import re
from pathlib import Path

from ..config import QueryCameraConfig
from ..errors import InLocError
from ..geometry import Camera

EXIF_IFD = 0x8769  # pointer to the Exif sub-IFD
FOCAL_35MM = 0xA405  # FocalLengthIn35mmFilm (mm), in the Exif sub-IFD
ORIENTATION = 0x0112  # 5..8: stored rotated by 90 degrees
FULL_FRAME_WIDTH_MM = 36.0  # the 35 mm-equivalent focal refers to a 36 mm wide frame (as InLoc's 28/36 * 4032)


def image_header(data: bytes, name: str | Path | None = None) -> tuple[int, int, float | None]:
    """(displayed width, displayed height, EXIF 35 mm focal length or None) from the header only."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
            if im.format in ("JPEG", "MPO", "TIFF", "WEBP"):
                exif = im.getexif()  # parsed from the header Pillow has already read
            else:  # PNG & co: getexif() DECODES the whole image to look for a trailing eXIf chunk (~0.8 s for
                exif = Image.Exif()  # a 6000x6000 PNG of 100 KB); only a chunk before the pixels counts here
                if im.info.get("exif"):
                    exif.load(im.info["exif"])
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


_NUMBER_SEP = re.compile(r"[,;\s]+")


def _shown(text: str, limit: int = 60) -> str:
    """``text`` for an error message: repr, cut to ``limit`` characters."""
    return repr(text) if len(text) <= limit else repr(text[:limit]) + f"... ({len(text)} characters)"


def parse_intrinsics_values(text: str, width: int, height: int) -> Camera:
    """``"fx,fy,cx,cy"`` or the nine numbers of K (row-major; commas, semicolons or spaces between them)
    -> Camera of size ``width x height``. Numbers only: never a path, nothing is opened (``inloc serve``)."""
    s = str(text).strip()
    parts = [v for v in _NUMBER_SEP.split(s.strip("[]")) if v]
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        vals = None
    if vals is None or len(vals) not in (4, 9):
        raise InLocError(
            f"intrinsics {_shown(s)}: expected four numbers 'fx,fy,cx,cy' or the nine numbers of "
            "the 3x3 K matrix (row by row)"
        )
    if not all(math.isfinite(v) for v in vals):
        raise InLocError(f"intrinsics {_shown(s)}: NaN or infinite values")
    if len(vals) == 4:
        return Camera(*vals, int(width), int(height))
    K = vals
    if K[1] != 0 or K[3] != 0 or K[6] != 0 or K[7] != 0 or K[8] != 1:
        raise InLocError(f"intrinsics {_shown(s)}: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
    return Camera(K[0], K[4], K[2], K[5], int(width), int(height))


def check_intrinsics(cam: Camera, cfg: QueryCameraConfig | None = None) -> Camera:
    """``cam`` when physically plausible for its image size, else InLocError saying why: the field of view
    across the long side within ``cfg.min_fov_deg .. cfg.max_fov_deg``, ``fx / fy`` within
    ``cfg.max_focal_aspect`` (either way), the principal point inside the image. One check for
    ``inloc localize`` and ``inloc serve`` (``fx = fy = 1e9`` once gave a "localized" pose 7,900 km away)."""
    cfg = cfg or QueryCameraConfig()
    w, h = cam.width, cam.height
    if not (0 <= cam.cx <= w and 0 <= cam.cy <= h):
        raise InLocError(
            f"intrinsics: principal point ({cam.cx:g}, {cam.cy:g}) is outside the {w}x{h} image "
            "(intrinsics for another image size?)"
        )
    f_long, side = (cam.fx, w) if w >= h else (cam.fy, h)
    fov = math.degrees(2 * math.atan(side / (2 * f_long)))
    if not (cfg.min_fov_deg <= fov <= cfg.max_fov_deg):
        raise InLocError(
            f"intrinsics: focal length {f_long:g} px gives a {fov:.3g} degree field of view across the "
            f"{side} px side, outside {cfg.min_fov_deg:g}..{cfg.max_fov_deg:g} (query_camera.min_fov_deg / "
            "max_fov_deg; intrinsics for another image size?)"
        )
    ratio, a = cam.fx / cam.fy, max(cfg.max_focal_aspect, 1 / cfg.max_focal_aspect)
    if not (1 / a <= ratio <= a):
        raise InLocError(f"intrinsics: fx / fy = {ratio:.3g} is outside 1/{a:g}..{a:g} (query_camera.max_focal_aspect)")
    return cam


def query_camera(
    width: int,
    height: int,
    intrinsics: str | Path | None = None,
    focal_35mm: float | None = None,
    cfg: QueryCameraConfig | None = None,
    allow_files: bool = True,
) -> tuple[Camera, str]:
    """(Camera, where it came from: "given" | "exif" | "default") for a ``width x height`` query.
    ``allow_files=False`` (``inloc serve``): ``intrinsics`` is numbers only, a path is never opened."""
    from .inloc_layout import iphone7_camera
    from .rgbd_frames import parse_intrinsics

    cfg = cfg or QueryCameraConfig()
    if intrinsics is not None and str(intrinsics).strip():
        if allow_files:
            cam = parse_intrinsics(intrinsics, width, height)
        else:
            cam = parse_intrinsics_values(str(intrinsics), width, height)
        return check_intrinsics(cam, cfg), "given"
    if cfg.use_exif_focal and focal_35mm:
        f = focal_35mm / FULL_FRAME_WIDTH_MM * max(width, height)
        try:  # a nonsense EXIF value (0.01 mm, 1e6 mm) is ignored: the default applies
            return check_intrinsics(Camera(f, f, (width - 1) / 2, (height - 1) / 2, width, height), cfg), "exif"
        except InLocError:
            pass
    return iphone7_camera(width, height), "default"


def camera_for_file(
    path: str | Path, intrinsics: str | Path | None = None, cfg: QueryCameraConfig | None = None
) -> Camera:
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
