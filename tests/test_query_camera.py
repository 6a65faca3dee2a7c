"""The query-camera rule shared by `inloc localize` and `inloc serve`: given > EXIF focal > iPhone 7 default."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from inloc.config import QueryCameraConfig
from inloc.datasets.imageio import decode_rgb
from inloc.datasets.inloc_layout import iphone7_camera
from inloc.datasets.query_camera import camera_for_file, image_header, query_camera
from inloc.errors import InLocError


def _jpeg(w: int, h: int, f35: int | None = None, orientation: int | None = None) -> bytes:
    exif = Image.Exif()
    if orientation:
        exif[0x0112] = orientation
    if f35:
        exif.get_ifd(0x8769)[0xA405] = f35
    buf = io.BytesIO()
    Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(buf, "JPEG", exif=exif.tobytes())
    return buf.getvalue()


def test_exif_focal_then_default(tmp_path):
    w, h, f35 = image_header(_jpeg(400, 300, f35=28))
    assert (w, h, f35) == (400, 300, 28.0)
    cam, src = query_camera(w, h, None, f35)
    assert src == "exif" and cam.fx == pytest.approx(28 / 36 * 400) and (cam.cx, cam.cy) == (199.5, 149.5)
    # 28 mm is the iPhone 7's: the EXIF rule and InLoc's default agree on its photos
    assert cam.fx == pytest.approx(iphone7_camera(400, 300).fx)
    cam, src = query_camera(w, h, None, f35, QueryCameraConfig(use_exif_focal=False))
    assert src == "default" and cam == iphone7_camera(400, 300)
    assert query_camera(*image_header(_jpeg(400, 300))[:2])[1] == "default"
    cam, src = query_camera(400, 300, "300,310,200,150", f35)
    assert src == "given" and (cam.fx, cam.fy, cam.cx, cam.cy) == (300, 310, 200, 150)
    with pytest.raises(InLocError, match="outside"):
        query_camera(400, 300, "300,300,2000,1500")
    p = tmp_path / "q.jpg"
    p.write_bytes(_jpeg(400, 300, f35=50))
    assert camera_for_file(p).fx == pytest.approx(50 / 36 * 400)


def test_exif_orientation_gives_the_decoded_size():
    data = _jpeg(400, 300, f35=28, orientation=6)  # stored landscape, shown portrait
    w, h, _ = image_header(data)
    assert (w, h) == (300, 400) and decode_rgb(data).shape[:2] == (400, 300)


def test_decode_errors_name_the_input():
    with pytest.raises(InLocError, match="upload.jpg"):
        decode_rgb(b"", "upload.jpg")
    with pytest.raises(InLocError, match="truncated"):
        decode_rgb(_jpeg(64, 48)[:-2], "cut.jpg")
