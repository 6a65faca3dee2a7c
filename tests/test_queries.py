"""inloc.datasets.queries.load_queries: what a ``--queries`` path is, and the queries' cameras."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from inloc.config import QueryCameraConfig
from inloc.datasets import rgbd_frames as rf
from inloc.datasets.imageio import write_rgb
from inloc.datasets.inloc_layout import iphone7_camera
from inloc.datasets.queries import load_queries
from inloc.errors import InLocError


def _images(folder: Path) -> Path:
    """A folder of generated images: two PNGs of different sizes, a JPEG, a broken 'image', a text file."""
    rng = np.random.default_rng(0)
    folder.mkdir()
    write_rgb(folder / "b.png", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    write_rgb(folder / "a.png", rng.integers(0, 255, (30, 40, 3), dtype=np.uint8))
    cv2.imwrite(str(folder / "c.JPG"), rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
    (folder / "d.jpg").write_bytes(b"not a jpeg")
    (folder / "notes.txt").write_text("not a query")
    return folder


def test_folder_of_images(tmp_path):
    qs = load_queries(_images(tmp_path / "q"))
    assert [q.name for q in qs] == ["a.png", "b.png", "c.JPG", "d.jpg"]  # sorted, images only (any case)
    a, b, c, d = qs
    assert (a.camera.width, a.camera.height) == (40, 30) and (c.camera.width, c.camera.height) == (80, 60)
    # no intrinsics, no EXIF: InLoc's iPhone 7 camera scaled to the image
    np.testing.assert_allclose(b.camera.K, iphone7_camera(64, 48).K)
    assert d.camera is None and d.problem and all(q.problem is None for q in (a, b, c))  # d fails alone
    assert all(q.pose is None for q in qs)


def test_one_image_and_given_intrinsics(tmp_path):
    folder = _images(tmp_path / "q")
    (q,) = load_queries(folder / "b.png", "50,51,32,24")
    assert q.name == "b.png" and q.camera.K[0, 0] == 50 and q.camera.K[1, 1] == 51 and q.camera.K[0, 2] == 32
    same = load_queries(folder / "b.png", query_camera=QueryCameraConfig(use_exif_focal=False))
    np.testing.assert_allclose(same[0].camera.K, iphone7_camera(64, 48).K)


def test_bad_paths_and_intrinsics(tmp_path):
    with pytest.raises(InLocError, match="not found"):
        load_queries(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InLocError, match="no query images"):
        load_queries(tmp_path / "empty")
    with pytest.raises(InLocError):
        load_queries(_images(tmp_path / "q"), "1,2,3")  # 3 numbers: not intrinsics


def test_rgbd_frames_folder_never_reads_poses(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    rng = np.random.default_rng(3)
    for i in range(4):
        write_rgb(d / f"frame-{i:06d}.color.png", rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
        cv2.imwrite(str(d / f"frame-{i:06d}.depth.png"), np.full((60, 80), 1500, np.uint16))
        (d / f"frame-{i:06d}.pose.txt").write_text("not a pose")  # would fail if read
    np.savetxt(tmp_path / "camera-intrinsics.txt", rf.SEVEN_SCENES_KINECT.depth_camera.scaled(80, 60).K)
    qs = load_queries(tmp_path, frames="1:4:2", color_intrinsics="70,70,40,30")
    assert [q.name for q in qs] == ["frame-000001.color.png", "frame-000003.color.png"]  # frames 1:4:2
    assert all(q.pose is None and q.camera.K[0, 0] == 70 for q in qs)
    qs = load_queries(tmp_path, "60,60,40,30", frames="0:4:2", color_intrinsics="70,70,40,30")
    assert all(q.camera.K[0, 0] == 60 for q in qs)  # --intrinsics: the colour camera


def test_inloc_layout_queries(tiny_building):
    qs = load_queries(tiny_building)
    assert len(qs) > 0 and all(q.pose is None and q.camera is not None for q in qs)
    given = load_queries(tiny_building, "100,100,10,10")
    assert [q.name for q in given] == [q.name for q in qs] and all(q.camera.K[0, 0] == 100 for q in given)
