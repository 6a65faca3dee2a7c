"""Batches as users run them (issue 27, items 5-8): camera provenance, formats and folders, rough edges,
hloc interop."""

from __future__ import annotations

import json
import os
import shutil
import socket
import stat
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from inloc import read_log
from inloc.cli import main
from inloc.datasets import rgbd_frames as rf
from inloc.datasets.imageio import image_size, read_rgb, write_rgb, write_text
from inloc.datasets.inloc_layout import read_inloc_layout
from inloc.datasets.queries import hloc_intrinsics, is_hloc_intrinsics, load_queries
from inloc.errors import InLocError
from inloc.geometry import Camera, Pose
from inloc.results import LocalizationResult

FAST = ["--set", "retrieval.top_k=8", "--set", "homography.rerank_top=3"]
SRC = str(Path(__file__).parents[1] / "src")


def _cli(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "inloc.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "PYTHONPATH": SRC},
    )


def _heic(path: Path, rgb: np.ndarray, orientation: int = 1, f35: float | None = None) -> Path:
    pillow_heif = pytest.importorskip("pillow_heif")
    pillow_heif.register_heif_opener()
    ex = Image.Exif()
    if orientation != 1:
        ex[0x0112] = orientation
    if f35:
        ex.get_ifd(0x8769)[0xA405] = f35
    Image.fromarray(rgb).save(path, exif=ex.tobytes())
    return path


# ------------------------------------------------------------------------------------ item 6: formats / folders
def test_heic_is_read_upright_with_its_exif_focal(tmp_path):
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:8, :16] = 255  # a marker in the top-left corner
    p = _heic(tmp_path / "a.heic", rgb, orientation=6, f35=28)
    img = read_rgb(p)
    assert img.shape == (64, 48, 3) and image_size(p) == (48, 64)  # rotated 90 deg clockwise: portrait
    assert img[:16, -8:].mean() > 200 and img[-16:, :8].mean() < 50  # the corner went to the top right
    q = load_queries(p)[0]
    assert q.camera_source == "exif" and q.camera.fx == pytest.approx(28 / 36 * 64)
    assert read_rgb(p, max_side=32).shape == (32, 24, 3)


def test_folder_of_only_heic(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(2):
        _heic(tmp_path / f"IMG_{i}.HEIC", rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    qs = load_queries(tmp_path)
    assert [q.name for q in qs] == ["IMG_0.HEIC", "IMG_1.HEIC"] and qs.skipped == []
    assert all(q.problem is None and q.camera_source == "default" for q in qs)
    rgb, cam = qs[0].load()
    assert rgb.shape == (40, 60, 3) and (cam.width, cam.height) == (60, 40)


def test_gif_first_frame(tmp_path):
    a, b = np.full((30, 40, 3), 200, np.uint8), np.zeros((30, 40, 3), np.uint8)
    Image.fromarray(a).save(tmp_path / "g.gif", save_all=True, append_images=[Image.fromarray(b)])
    img = read_rgb(tmp_path / "g.gif")
    assert img.shape == (30, 40, 3) and img.mean() > 150
    assert load_queries(tmp_path / "g.gif")[0].camera is not None


def test_folder_lists_what_it_skips_and_walks_subfolders_on_request(tmp_path):
    rng = np.random.default_rng(1)
    write_rgb(tmp_path / "a.jpg", rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "sub").mkdir()
    write_rgb(tmp_path / "sub" / "b.png", rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    (tmp_path / "sub" / "b.xmp").write_text("<x/>")
    qs = load_queries(tmp_path)
    assert [q.name for q in qs] == ["a.jpg"]
    assert dict(qs.skipped)["notes.txt"].startswith("not an image")
    assert "--recursive" in dict(qs.skipped)["sub/"]
    qs = load_queries(tmp_path, recursive=True)
    assert [q.name for q in qs] == ["a.jpg", "sub/b.png"]
    assert sorted(dict(qs.skipped)) == ["notes.txt", "sub/b.xmp"]


# ------------------------------------------------------------------------------------ item 5: cameras
def test_query_camera_sources(tmp_path, tiny_building):
    rng = np.random.default_rng(2)
    write_rgb(tmp_path / "a.jpg", rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    assert load_queries(tmp_path / "a.jpg")[0].camera_source == "default"
    assert load_queries(tmp_path / "a.jpg", "50,50,30,20")[0].camera_source == "given"
    layout = load_queries(tiny_building)
    assert {q.camera_source for q in layout} <= {"layout", "default"} and layout[0].camera_source is not None


def _rgbd_folder(root: Path, n: int = 3) -> Path:
    root.mkdir(parents=True)
    rng = np.random.default_rng(3)
    for i in range(n):
        write_rgb(root / f"frame-{i:06d}.color.png", rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
        cv2.imwrite(str(root / f"frame-{i:06d}.depth.png"), np.full((60, 80), 1500, np.uint16))
        np.savetxt(root / f"frame-{i:06d}.pose.txt", np.eye(4))
    np.savetxt(root / "camera-intrinsics.txt", rf.SEVEN_SCENES_KINECT.depth_camera.scaled(80, 60).K)
    return root


def test_rgbd_without_colour_calibration_is_refused_unless_named(tmp_path):
    root = _rgbd_folder(tmp_path / "F")
    with pytest.raises(InLocError, match="--camera 7scenes"):
        load_queries(root)
    qs = load_queries(root, camera="7scenes")
    assert len(qs) == 3 and qs[0].camera_source == "7scenes"
    assert load_queries(root, registered=True)[0].camera is not None
    assert load_queries(root, color_intrinsics="70,70,40,30")[0].camera_source == "given"
    r = _cli("build", str(root), "--out", str(tmp_path / "db"))
    assert r.returncode == 2 and "--color-intrinsics" in r.stderr and "--camera 7scenes" in r.stderr


def test_old_rgbd_store_keeps_the_7scenes_camera(tmp_path):
    from inloc.datasets.source import SourceSpec
    from inloc.store import Store

    s = Store(tmp_path / "db")
    write_text(s.source_path, json.dumps({"kind": "rgbd", "root": str(tmp_path)}))
    assert s.read_source() == SourceSpec("rgbd", str(tmp_path), camera="7scenes")


def test_localize_refuses_build_time_keys(tiny_db, capsys):
    for key in (
        "dense.grid_step=4",
        "retrieval.method=netvlad",
        "image.max_side=100",
        "retrieval.densevlad.max_side=100",
    ):
        assert main(["localize", str(tiny_db), "--queries", "x.jpg", "--out", "/nonexistent/r.txt", "--set", key]) == 2
        err = capsys.readouterr().err
        assert key.split("=")[0] in err and "fixed when the database was built" in err
    assert main(["serve", str(tiny_db), "--set", "dense.grid_step=4"]) == 2  # before anything is loaded
    assert "dense.grid_step" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ one run on a photo folder
@pytest.fixture(scope="module")
def photo_run(tiny_building, tiny_db, tmp_path_factory):
    """`inloc localize` on a folder of photos: a query copy (no EXIF: default camera), the same query as HEIC,
    a notes.txt and a subfolder; with --pairs-out."""
    q = read_inloc_layout(tiny_building).queries[0]
    d = tmp_path_factory.mktemp("photos")
    shutil.copy(q.image_path, d / "a.jpg")
    try:
        _heic(d / "b.heic", read_rgb(q.image_path))
    except pytest.skip.Exception:
        pass
    (d / "notes.txt").write_text("taken on the 3rd floor")
    (d / "old").mkdir()
    out = tmp_path_factory.mktemp("photo_out") / "res.txt"
    r = _cli(
        "localize",
        str(tiny_db),
        "--queries",
        str(d),
        "--out",
        str(out),
        "--pairs-out",
        str(out.parent / "pairs.txt"),
        *FAST,
        timeout=600,
    )
    return d, out, r, q


def test_photo_folder_run_names_skips_camera_sources_and_writes_pairs(photo_run):
    d, out, r, q = photo_run
    assert r.returncode in (0, 1), r.stderr
    assert "skipped notes.txt: not an image" in r.stderr and "skipped old/: a folder" in r.stderr
    log = {x.query: x for x in read_log(out.with_suffix(".log.jsonl"))}
    n = len(log)
    assert all(x.camera_source == "default" for x in log.values())
    assert f"{n} of {n} queries used the default iPhone 7 camera" in r.stdout and "--intrinsics" in r.stdout
    rec = json.loads(out.with_suffix(".log.jsonl").read_text().splitlines()[-1])
    assert rec["camera_source"] == "default"
    if rec["pose"] is not None:
        assert set(rec["pose"]) == {"q_wxyz", "t"}
    pairs = [ln.split() for ln in (out.parent / "pairs.txt").read_text().splitlines()]
    want = [[x.query, db] for x in log.values() for db, _ in x.shortlist]
    assert pairs and sorted(pairs) == sorted(want) and all(len(p) == 2 for p in pairs)


def test_report_draws_a_photo_folder_run_with_queries(photo_run, tiny_db, tmp_path):
    d, out, r, q = photo_run
    log = str(out.with_suffix(".log.jsonl"))
    rep = _cli("report", str(tiny_db), "--log", log, "--out", str(tmp_path / "rep"), "--queries", str(d))
    assert rep.returncode == 0, rep.stderr
    page = (tmp_path / "rep" / "index.html").read_text()
    assert page.count("_query.png") >= 1 and "a_jpg_query.png" in page


# ------------------------------------------------------------------------------------ item 7: rough edges
def test_version():
    r = _cli("--version")
    assert r.returncode == 0 and r.stdout.startswith("inloc ")


def test_serve_checks_the_port_before_loading(tmp_path):
    from inloc.service import check_port

    with pytest.raises(InLocError, match="out of range"):
        check_port("127.0.0.1", 99999)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    try:
        with pytest.raises(InLocError, match="cannot listen on"):
            check_port("127.0.0.1", s.getsockname()[1])
        # the database is not even opened: a folder that is no database still gets the port error
        r = _cli("serve", str(tmp_path / "no_db"), "--port", str(s.getsockname()[1]))
        assert r.returncode == 2 and "cannot listen on" in r.stderr and "Traceback" not in r.stderr
    finally:
        s.close()
    r = _cli("serve", str(tmp_path / "no_db"), "--port", "99999")
    assert r.returncode == 2 and "out of range" in r.stderr and "Traceback" not in r.stderr


def test_unknown_floor_names_the_floors(tiny_building, tiny_db, capsys):
    from inloc import Localizer

    q = read_inloc_layout(tiny_building).queries[0]
    assert (
        main(["localize", str(tiny_db), "--queries", str(q.image_path), "--out", "/nonexistent/r.txt", "--floor", "F9"])
        == 2
    )
    err = capsys.readouterr().err
    assert "unknown floor 'F9'; this database has [" in err
    loc = Localizer(tiny_db)
    assert loc.localize(q, floor="F9").reason.startswith("unknown floor 'F9'")


def test_build_of_photos_or_colmap_says_why_it_is_no_map(tmp_path):
    (tmp_path / "photos").mkdir()
    write_rgb(tmp_path / "photos" / "a.jpg", np.zeros((40, 60, 3), np.uint8))
    r = _cli("build", str(tmp_path / "photos"), "--out", str(tmp_path / "db"))
    assert r.returncode == 2 and "photos is not a map" in r.stderr and "depth" in r.stderr
    (tmp_path / "colmap").mkdir()
    for n in ("cameras.txt", "images.txt", "points3D.txt"):
        (tmp_path / "colmap" / n).write_text("# empty\n")
    r = _cli("build", str(tmp_path / "colmap"), "--out", str(tmp_path / "db"))
    assert r.returncode == 2 and "COLMAP model" in r.stderr and "not supported yet" in r.stderr


def test_tiny_image_is_a_clear_failure_and_the_path_is_said_once(tiny_db, tmp_path):
    from inloc import Localizer

    write_rgb(tmp_path / "dot.png", np.zeros((1, 1, 3), np.uint8))
    (tmp_path / "bad.jpg").write_bytes(b"nope" * 10)
    qs = {q.name: q for q in load_queries(tmp_path)}
    loc = Localizer(tiny_db)
    r = loc.localize(qs["dot.png"])
    assert r.status == "failed" and "image too small (1x1)" in r.reason and "at least 16 px" in r.reason
    for name in ("dot.png", "bad.jpg"):
        reason = loc.localize(qs[name]).reason
        assert reason.count(str(tmp_path / name)) == 1, reason


def test_result_repr_is_short():
    pose = Pose(np.eye(3), np.array([1.0, 2.0, 3.0]))
    r = LocalizationResult(
        "q.jpg", "localized", pose, "db.jpg", inlier_q_xy=np.zeros((5000, 2)), inlier_db_xy=np.zeros((5000, 2))
    )
    s = repr(r)
    assert len(s) < 300 and "q.jpg" in s and "db.jpg" in s and "localized" in s and "n_inliers" in s
    assert "(-1.000, -2.000, -3.000)" in s


def test_log_pose_layout_is_q_wxyz_and_old_logs_still_read():
    pose = Pose.from_qt([0.5, 0.5, 0.5, 0.5], [1.0, 2.0, 3.0])
    d = LocalizationResult("q", "localized", pose, camera_source="exif").to_json()
    assert set(d["pose"]) == {"q_wxyz", "t"} and d["camera_source"] == "exif"
    back = LocalizationResult.from_json(d)
    assert np.allclose(back.pose.quaternion, pose.quaternion) and back.camera_source == "exif"
    d["pose"] = {"q": d["pose"]["q_wxyz"], "t": d["pose"]["t"]}  # the layout before
    del d["camera_source"]
    old = LocalizationResult.from_json(d)
    assert np.allclose(old.pose.t, pose.t) and old.camera_source is None


def test_written_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        write_text(tmp_path / "a.txt", "x")
        assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o644
        os.umask(0o077)
        write_text(tmp_path / "b.txt", "x")
        assert stat.S_IMODE((tmp_path / "b.txt").stat().st_mode) == 0o600
    finally:
        os.umask(old)


# ------------------------------------------------------------------------------------ item 8: hloc
def test_hloc_queries_with_intrinsics(tmp_path):
    rng = np.random.default_rng(4)
    d = tmp_path / "q"
    d.mkdir()
    for n in ("a.jpg", "b.jpg", "c.jpg", "d.jpg"):
        write_rgb(d / n, rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    f = tmp_path / "queries_with_intrinsics.txt"
    f.write_text(
        "# hloc\nquery/a.jpg PINHOLE 60 40 50 52 30 20\nquery/b.jpg SIMPLE_PINHOLE 120 80 100 60 40\n"
        "query/c.jpg SIMPLE_RADIAL 60 40 50 30 20 0.01\n"
    )
    assert is_hloc_intrinsics(f) and not is_hloc_intrinsics(tmp_path / "nope.txt")
    np.savetxt(tmp_path / "K.txt", np.eye(3))
    assert not is_hloc_intrinsics(tmp_path / "K.txt")
    cams = hloc_intrinsics(f)
    assert cams["query/a.jpg"] == Camera(50, 52, 30, 20, 60, 40) and "distortion" in cams["query/c.jpg"]
    qs = {q.name: q for q in load_queries(d, str(f))}
    assert qs["a.jpg"].camera == Camera(50, 52, 30, 20, 60, 40) and qs["a.jpg"].camera_source == "given"
    assert qs["b.jpg"].camera.fx == pytest.approx(50) and qs["b.jpg"].camera.width == 60  # scaled to the image
    assert qs["c.jpg"].camera is None and "SIMPLE_RADIAL" in qs["c.jpg"].problem
    assert qs["d.jpg"].camera_source == "default"  # not in the file
    f.write_text("a.jpg PINHOLE 60 40 50\n")
    with pytest.raises(InLocError, match="PINHOLE takes 4 parameters"):
        load_queries(d, str(f))


def test_cli_hloc_queries_option(tiny_db, tmp_path, capsys):
    f = tmp_path / "K.txt"
    np.savetxt(f, np.eye(3))
    assert (
        main(
            [
                "localize",
                str(tiny_db),
                "--queries",
                str(tmp_path),
                "--out",
                str(tmp_path / "r.txt"),
                "--hloc-queries",
                str(f),
            ]
        )
        == 2
    )
    assert "not an hloc queries_with_intrinsics.txt" in capsys.readouterr().err


def test_pairs_lines():
    from inloc.interchange.hloc import pairs_lines

    rs = [
        LocalizationResult("q1.jpg", "localized", shortlist=[("db/a.jpg", 0.9), ("db/b.jpg", 0.5)]),
        LocalizationResult("q2.jpg", "failed"),
    ]
    assert pairs_lines(rs) == ["q1.jpg db/a.jpg", "q1.jpg db/b.jpg"]
    with pytest.raises(InLocError, match="whitespace"):
        pairs_lines([LocalizationResult("my photo.jpg", "rejected", shortlist=[("a", 1.0)])])


def test_heic_upload_decodes(tmp_path):
    from inloc.datasets.imageio import decode_rgb
    from inloc.datasets.query_camera import image_header

    rgb = np.random.default_rng(5).integers(0, 255, (40, 60, 3), dtype=np.uint8)
    data = _heic(tmp_path / "u.heic", rgb, orientation=6, f35=26).read_bytes()
    w, h, f35 = image_header(data, "u.heic")
    assert (w, h, f35) == (40, 60, 26)
    assert decode_rgb(data, "u.heic").shape == (60, 40, 3)
