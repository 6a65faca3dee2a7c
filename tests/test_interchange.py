"""COLMAP / kapture out and in (issue 15): exact round trips, the pose and pixel conventions checked against
the libraries' own projection, and a kapture written here that builds and localizes."""

from __future__ import annotations

import numpy as np
import pytest

from inloc.cli import main
from inloc.datasets.inloc_layout import read_inloc_layout
from inloc.datasets.results import read_results
from inloc.errors import InLocError
from inloc.geometry import pose_error
from inloc.interchange import CameraRecord, database_records, result_records

pycolmap = pytest.importorskip("pycolmap")
pytest.importorskip("kapture")

from inloc.interchange.colmap import read_colmap, write_colmap  # noqa: E402
from inloc.interchange.kapture_io import read_kapture, read_kapture_records, write_kapture  # noqa: E402


def _same(a: list[CameraRecord], b: list[CameraRecord]) -> None:
    assert sorted(r.name for r in a) == sorted(r.name for r in b)
    bb = {r.name: r for r in b}
    for r in a:
        s = bb[r.name]
        assert r.floor == s.floor and r.camera.width == s.camera.width and r.camera.height == s.camera.height
        assert np.allclose(
            [r.camera.fx, r.camera.fy, r.camera.cx, r.camera.cy],
            [s.camera.fx, s.camera.fy, s.camera.cx, s.camera.cy],
            rtol=0,
            atol=1e-9,
        )
        assert np.allclose(r.pose.matrix(), s.pose.matrix(), rtol=0, atol=1e-9)


def _subset(tiny_building, n_per_floor=5):
    ds = read_inloc_layout(tiny_building)
    names = []
    for f in ds.floors:
        names += [d.name for d in ds.database if d.floor == f][:n_per_floor]
    return ds, names


def test_colmap_round_trip_and_convention(tiny_building, tiny_results, tmp_path):
    ds, names = _subset(tiny_building)
    floor_of = {d.name: d.floor for d in ds.database}
    recs = database_records(ds, names) + result_records(tiny_results, floor_of)
    dirs = write_colmap(tmp_path, recs)
    assert sorted(d.name for d in dirs) == sorted({r.floor for r in recs})
    back = [r for d in dirs for r in read_colmap(d)]
    _same(recs, back)
    assert (dirs[0] / "points3D.txt").is_file()
    # the file says world->camera qw qx qy qz tx ty tz, as ours; COLMAP pixels are ours + 0.5
    r = recs[0]
    line = next(
        ln
        for ln in (tmp_path / r.floor / "images.txt").read_text().splitlines()
        if ln.strip() and not ln.startswith("#") and ln.split()[-1] == r.name
    )
    assert np.allclose([float(v) for v in line.split()[1:8]], [*r.pose.quaternion, *r.pose.t], atol=1e-12)
    rec = pycolmap.Reconstruction(str(tmp_path / r.floor))
    im = next(i for i in rec.images.values() if i.name == r.name)
    X = r.pose.inverse().transform(np.array([[0.3, -0.2, 2.0], [-0.5, 0.4, 3.0]]))  # world points in front
    theirs = rec.cameras[im.camera_id].img_from_cam(np.array([im.cam_from_world() * x for x in X]))
    ours, _ = r.camera.project(r.pose.transform(X))
    assert np.allclose(theirs, ours + 0.5, atol=1e-6)


def test_kapture_round_trip_with_depth(tiny_building, tmp_path):
    ds, names = _subset(tiny_building, 3)
    recs = database_records(ds, names, with_depth=True)
    dirs = write_kapture(tmp_path / "k", recs, images="link")
    assert {d.name for d in dirs} == set(ds.floors)
    for d in dirs:
        assert (d / "sensors" / "trajectories.txt").is_file() and (d / "sensors" / "records_depth.txt").is_file()
    _same(recs, read_kapture_records(tmp_path / "k"))
    back = read_kapture(tmp_path / "k")  # a database: world XYZ from the depth maps
    assert sorted(d.name for d in back.database) == sorted(names)
    orig = ds.db_by_name()
    for d in back.database[:4]:
        a, b = orig[d.name].load_xyz(), d.load_xyz()
        ok = np.isfinite(a).all(axis=2)
        assert ok.mean() > 0.5 and np.array_equal(ok, np.isfinite(b).all(axis=2))
        pose, cam = orig[d.name].pose, orig[d.name].camera
        za, zb = pose.transform(a[ok])[:, 2], pose.transform(b[ok])[:, 2]
        assert np.allclose(zb, za, rtol=1e-5, atol=1e-5)  # the same z-depth (float32 in the .depth file) ...
        uv, _ = cam.project(pose.transform(b[ok]))  # ... on each pixel's own ray (a cutout's XYZ need not be)
        assert np.allclose(uv, cam.pixel_grid()[ok], atol=1e-3)
        assert np.array_equal(d.load_image(), orig[d.name].load_image())
    # the trajectory lines hold the pose as written (world -> device, qw first)
    r = recs[0]
    lines = (tmp_path / "k" / r.floor / "sensors" / "trajectories.txt").read_text().splitlines()
    vals = [float(v) for v in [ln for ln in lines if not ln.startswith("#")][0].split(",")[2:]]
    assert np.allclose(vals, [*r.pose.quaternion, *r.pose.t], atol=1e-12)


def test_kapture_refuses_distorted_cameras_and_paths_outside(tmp_path):
    import kapture
    from kapture.io.csv import kapture_to_dir

    for params, model, path, msg in (
        (["64", "48", "50", "32", "24", "0.1"], "SIMPLE_RADIAL", "a.jpg", "undistort"),
        (["64", "48", "50", "50", "32", "24"], "PINHOLE", "../a.jpg", "leaves"),
    ):
        root = tmp_path / model
        s = kapture.Sensors()
        s["c"] = kapture.Camera(model, [float(v) for v in params])
        rc = kapture.RecordsCamera()
        rc[0, "c"] = path
        kapture_to_dir(str(root), kapture.Kapture(sensors=s, records_camera=rc))
        with pytest.raises(InLocError, match=msg):
            read_kapture(root, as_queries=True)


def test_kapture_source_builds_and_localizes(tiny_building, tiny_results, tmp_path):
    ds = read_inloc_layout(tiny_building)
    ref = ds.reference_poses()
    by_name = {q.name: q for q in ds.queries}
    # a query the full database localizes, and the database images of its best scan (one scan: a quick build)
    r = next(r for r in tiny_results if r.localized and pose_error(ref[r.query], r.pose)[0] < 0.25)
    scan = ds.db_by_name()[r.db_name].scan
    names = [d.name for d in ds.database if d.scan == scan]
    write_kapture(tmp_path / "map", database_records(ds, names, with_depth=True))
    q = by_name[r.query]
    write_kapture(tmp_path / "queries", [CameraRecord(q.name, q.camera, q.pose, q.floor, q.image_path)])
    assert main(["build", str(tmp_path / "map"), "--out", str(tmp_path / "db")]) == 0
    out = tmp_path / "res.txt"
    assert main(["localize", str(tmp_path / "db"), "--queries", str(tmp_path / "queries"), "--out", str(out)]) == 0
    got = read_results(out)
    assert list(got) == [q.name]
    dt, dr = pose_error(q.pose, got[q.name])
    assert dt < 0.25 and dr < 10.0
    # and out again: the database's poses as COLMAP equal the kapture's
    assert main(["export", "colmap", "--db", str(tmp_path / "db"), "--out", str(tmp_path / "colmap")]) == 0
    _same(read_kapture_records(tmp_path / "map"), read_colmap(tmp_path / "colmap" / q.floor))
    assert (
        main(
            ["export", "kapture", "--results", str(out), "--db", str(tmp_path / "db"), "--out", str(tmp_path / "kres")]
        )
        == 0
    )
    back = read_kapture_records(tmp_path / "kres")
    assert [b.name for b in back] == [q.name] and np.allclose(back[0].pose.matrix(), got[q.name].matrix(), atol=1e-9)
