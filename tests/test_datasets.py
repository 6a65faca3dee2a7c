"""Readers/writers: results files, InLoc layout round trip, panorama cutouts of a known geometry,
RGB-D frames with depth -> colour registration, and bad inputs."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation

from inloc.datasets import rgbd_frames as rf
from inloc.datasets.imageio import read_rgb, write_rgb
from inloc.datasets.inloc_layout import InLocWriter, export_dataset, read_inloc_layout
from inloc.datasets.panorama import cutout_camera, cutout_rotation, pano_bearings, panorama_to_cutouts
from inloc.datasets.results import read_results, write_results
from inloc.errors import InLocError
from inloc.geometry import Camera, Pose, project_points


def rand_pose(rng, scale=2.0) -> Pose:
    return Pose(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3) * scale)


# --------------------------------------------------------------------------------------- results
def test_results_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    poses = {f"IMG_{i:04d}.JPG": rand_pose(rng) for i in range(10)}
    write_results(tmp_path / "r.txt", poses)
    back = read_results(tmp_path / "r.txt")
    assert list(back) == list(poses)
    for k, p in poses.items():
        np.testing.assert_allclose(back[k].R, p.R, atol=1e-12)
        np.testing.assert_allclose(back[k].t, p.t, atol=1e-12)


@pytest.mark.parametrize(
    "line", ["q 1 0 0 0 0 nan 0", "q 1 0 0 0 0 inf 0", "q 1 0 0 0 0 0", "q 1 0 0 0 0 x 0", "q 0 0 0 0 0 0 0"]
)
def test_results_bad_lines_raise(tmp_path, line):
    p = tmp_path / "r.txt"
    p.write_text("ok 1 0 0 0 0 0 0\n" + line + "\n")
    with pytest.raises(InLocError, match="r.txt"):
        read_results(p)


def test_results_missing_file_and_whitespace_name(tmp_path):
    with pytest.raises(InLocError, match="not found"):
        read_results(tmp_path / "none.txt")
    write_results(tmp_path / "r.txt", {"a b": Pose.identity()})  # escaped (issue 27): a%20b, read back as "a b"
    assert (tmp_path / "r.txt").read_text().startswith("a%20b ") and list(read_results(tmp_path / "r.txt")) == ["a b"]
    with pytest.raises(InLocError, match="empty query name"):
        write_results(tmp_path / "r.txt", {"": Pose.identity()})


# ------------------------------------------------------------------------------- images, formats
def test_bad_images_raise(tmp_path):
    with pytest.raises(InLocError, match="not found"):
        read_rgb(tmp_path / "missing.jpg")
    img = (np.random.default_rng(0).uniform(0, 255, (64, 80, 3))).astype(np.uint8)
    write_rgb(tmp_path / "ok.jpg", img)
    assert read_rgb(tmp_path / "ok.jpg").shape == (64, 80, 3)
    data = (tmp_path / "ok.jpg").read_bytes()
    (tmp_path / "trunc.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(InLocError, match="trunc.jpg"):
        read_rgb(tmp_path / "trunc.jpg")
    (tmp_path / "garbage.png").write_bytes(b"this is not an image at all" * 10)
    with pytest.raises(InLocError, match="garbage.png"):
        read_rgb(tmp_path / "garbage.png")


def test_not_a_layout_raises(tmp_path):
    with pytest.raises(InLocError, match="not an InLoc layout"):
        read_inloc_layout(tmp_path)


# ---------------------------------------------------------------------------- InLoc layout (.mat)
def _P_after() -> np.ndarray:
    P = np.eye(4)
    P[:3, :3] = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    P[:3, 3] = [10.0, -5.0, 0.3]
    return P


def test_inloc_writer_reader_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    cam = Camera(70.0, 71.0, 31.5, 23.5, 64, 48)
    P = _P_after()
    xyz = rng.normal(size=(48, 64, 3)).astype(np.float32)
    xyz[3:7, 5:9] = np.nan
    rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    pts, cols = rng.normal(size=(100, 3)).astype(np.float32), rng.integers(0, 255, (100, 3), dtype=np.uint8)
    pose, qpose = rand_pose(rng), rand_pose(rng)
    qcam = Camera(50.0, 50.0, 40.0, 30.0, 80, 60)
    with InLocWriter(tmp_path / "L") as w:
        w.add_scan("F1", "F1", "007", P, pts, cols)
        name = w.add_cutout("F1", "F1", "007", 30, -30, rgb, xyz, cam, pose)
        w.add_query("q1.jpg", rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), qcam, qpose, "F1")
    ds = read_inloc_layout(tmp_path / "L")
    (d,) = ds.database
    assert d.name == name == "F1/007/F1_cutout_007_30_-30.jpg"
    assert d.camera == cam and d.floor == "F1" and d.scan == "F1/007"
    np.testing.assert_allclose(d.pose.matrix(), pose.matrix(), atol=1e-12)
    got = d.load_xyz()
    want = (xyz.reshape(-1, 3) @ P[:3, :3].T + P[:3, 3]).reshape(xyz.shape)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], atol=1e-5)
    m = scipy.io.loadmat(str(d.image_path) + ".mat")
    np.testing.assert_array_equal(m["RGBcut"], rgb)  # the .mat keeps the exact RGB
    sx, sc = ds.scans["F1/007"].load()
    np.testing.assert_allclose(sx, pts @ P[:3, :3].T + P[:3, 3], atol=1e-5)
    np.testing.assert_array_equal(sc, cols)
    (q,) = ds.queries
    assert q.name == "q1.jpg" and q.camera == qcam and q.floor == "F1" and ds.query_floors == ("F1",)
    np.testing.assert_allclose(q.pose.matrix(), qpose.matrix(), atol=1e-12)


def test_wrong_shape_xyzcut_raises(tmp_path):
    cam = Camera(70.0, 70.0, 31.5, 23.5, 64, 48)
    with InLocWriter(tmp_path / "L") as w:
        w.add_scan("F1", "F1", "001", np.eye(4))
        w.add_cutout(
            "F1",
            "F1",
            "001",
            0,
            0,
            np.zeros((48, 64, 3), np.uint8),
            np.zeros((48, 64, 3), np.float32),
            cam,
            Pose.identity(),
        )
    (d,) = read_inloc_layout(tmp_path / "L").database
    mat = str(d.image_path) + ".mat"
    scipy.io.savemat(mat, {"RGBcut": np.zeros((48, 64, 3), np.uint8), "XYZcut": np.zeros((48, 64))})
    with pytest.raises(InLocError, match="XYZcut"):
        d.load_xyz()
    scipy.io.savemat(mat, {"RGBcut": np.zeros((48, 64, 3), np.uint8), "XYZcut": np.zeros((40, 64, 3))})
    with pytest.raises(InLocError, match="XYZ has shape"):
        d.load_xyz()


# ----------------------------------------------------------------------------- panorama cutouts
BOX_LO, BOX_HI = np.array([-3.0, -2.0, -1.2]), np.array([4.0, 2.5, 1.5])


def box_range(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range along unit rays d (...x3) from the origin to the inside of the box, and |cos| of incidence."""
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, BOX_HI / d, np.where(d < 0, BOX_LO / d, np.inf))
    axis = np.argmin(t, axis=-1)
    r = np.take_along_axis(t, axis[..., None], -1)[..., 0]
    cos = np.abs(np.take_along_axis(d, axis[..., None], -1)[..., 0])
    return r, cos


@pytest.fixture(scope="module")
def box_pano():
    H = 512
    b = pano_bearings(2 * H, H)
    rng_, _ = box_range(b)
    rgb = np.random.default_rng(3).integers(0, 255, (H, 2 * H, 3), dtype=np.uint8)
    cam = cutout_camera(160, 120, 60.0)
    return rgb, rng_, cam, panorama_to_cutouts(rgb, rng_, cam), 0.5 * np.sqrt(2) * np.pi / H


def test_cutout_xyz_equals_analytic_ray_intersection(box_pano):
    _, _, cam, cuts, dtheta = box_pano
    assert len(cuts) == 36
    worst = 0.0
    for c in cuts:
        rays = cam.bearings(cam.pixel_grid().reshape(-1, 2)) @ c.pose_in_scan.R
        r, cos = box_range(rays)
        want = rays * r[:, None]
        err = np.linalg.norm(c.xyz.reshape(-1, 3) - want, axis=1)
        # nearest panorama sample: its ray is off by <= dtheta, so the point moves along the surface by
        # <= r*tan(dtheta)/cos(incidence), incidence on the wall of the analytic or of the sampled point
        got = c.xyz.reshape(-1, 3).astype(float)
        _, cos_got = box_range(got / np.linalg.norm(got, axis=1, keepdims=True))
        bound = 1.05 * r * np.tan(dtheta) / np.minimum(cos, cos_got) + 1e-5
        worst = max(worst, float(np.max(err / bound)))
        assert np.median(err / r) < dtheta
    assert worst < 1.0


def test_cutout_angles_convention():
    axis = lambda yaw, pitch: cutout_rotation(yaw, pitch)[2]  # noqa: E731  optical axis in the scan frame
    np.testing.assert_allclose(axis(0, 0), [-1, 0, 0], atol=1e-12)  # yaw 0 looks along -x
    assert axis(0, 30)[2] == pytest.approx(np.sin(np.radians(30)))  # positive pitch looks up
    assert axis(0, -30)[2] == pytest.approx(-np.sin(np.radians(30)))
    for yaw in range(0, 360, 30):
        c = np.clip(axis(yaw, 0) @ axis(yaw + 30, 0), -1, 1)
        assert np.degrees(np.arccos(c)) == pytest.approx(30)
        up = cutout_rotation(yaw, 0).T @ [0, -1, 0]  # image up = scan +z at pitch 0
        np.testing.assert_allclose(up, [0, 0, 1], atol=1e-12)


def test_layout_cutout_pose_reprojects_xyzcut(tmp_path, box_pano):
    rgb_pano, _, cam, cuts, dtheta = box_pano
    P = _P_after()
    with InLocWriter(tmp_path / "L") as w:
        w.add_scan("F2", "F2", "042", P)
        for c in cuts[::5]:
            w.add_cutout("F2", "F2", "042", c.yaw, c.pitch, c.rgb, c.xyz, c.camera, Pose.identity())
    for side in ("poses.txt", "cameras.txt"):  # force the yaw/pitch + P_after convention, as real InLoc
        (tmp_path / "L/database" / side).unlink()
    ds = read_inloc_layout(tmp_path / "L")
    assert len(ds.database) == len(cuts[::5])
    # a ray off by dtheta moves a pixel by <= f*dtheta*(1 + rho^2) (rho = normalised radius)
    xn = (cam.pixel_grid().reshape(-1, 2) - [cam.cx, cam.cy]) / cam.fx
    px_bound = 1.05 * cam.fx * np.tan(dtheta) * (1 + np.sum(xn**2, axis=1))
    for d in ds.database:
        assert d.camera == cam
        xyz = d.load_xyz().reshape(-1, 3)
        ok = np.isfinite(xyz[:, 0])
        assert ok.all()
        uv, z = project_points(d.pose, d.camera, xyz)
        err = np.linalg.norm(uv - d.camera.pixel_grid().reshape(-1, 2), axis=1)
        assert np.all(err < px_bound) and np.all(z > 0)


def test_panorama_bad_input():
    with pytest.raises(InLocError):
        panorama_to_cutouts(np.zeros((10, 30, 3), np.uint8), np.ones((10, 30)))  # not 2:1
    with pytest.raises(InLocError):
        panorama_to_cutouts(np.zeros((10, 20, 3), np.uint8), np.ones((10, 21)))


# -------------------------------------------------------------------------------- RGB-D frames
DEPTH_CAM = Camera(100.0, 100.0, 39.5, 29.5, 80, 60)
COLOR_CAM = Camera(90.0, 91.0, 41.0, 28.0, 80, 60)
D2C = Pose(Rotation.from_euler("y", 1.0, degrees=True).as_matrix(), [0.025, 0.006, 0.011])
PLANE_Z = 2.0  # fronto-parallel plane z = 2 m in the COLOUR camera frame
DSCALE = 10000.0


def plane_depth() -> np.ndarray:
    """Analytic depth (depth camera) of the plane z_colour = PLANE_Z."""
    r = DEPTH_CAM.backproject(DEPTH_CAM.pixel_grid().reshape(-1, 2), np.ones(80 * 60))
    s = (PLANE_Z - D2C.t[2]) / (r @ D2C.R[2])
    return s.reshape(60, 80)


def write_frames(root: Path, depths, poses_c2w, sub="frames", start=0):
    d = root / sub if sub else root
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(4)
    for i, (dep, T) in enumerate(zip(depths, poses_c2w), start):
        write_rgb(d / f"frame-{i:06d}.color.png", rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
        cv2.imwrite(str(d / f"frame-{i:06d}.depth.png"), dep)
        np.savetxt(d / f"frame-{i:06d}.pose.txt", T)
    np.savetxt(root / "camera-intrinsics.txt", DEPTH_CAM.K)


def c2w(rng) -> np.ndarray:
    return rand_pose(rng).cam_to_world()


def test_registration_matches_analytic_plane(tmp_path):
    rng = np.random.default_rng(5)
    dep = np.round(plane_depth() * DSCALE).astype(np.uint16)
    Ts = [c2w(rng) for _ in range(3)]
    write_frames(tmp_path, [dep] * 3, Ts)
    depth_cam = rf.parse_intrinsics(tmp_path / "camera-intrinsics.txt", 80, 60)
    assert depth_cam == DEPTH_CAM
    ds = rf.read_rgbd_frames(tmp_path, None, COLOR_CAM, depth_cam, D2C, depth_scale=DSCALE)
    assert [d.name for d in ds.database] == [f"frame-{i:06d}.color.png" for i in range(3)]
    # analytic: the colour pixel's ray meets the plane
    want_c = COLOR_CAM.backproject(COLOR_CAM.pixel_grid().reshape(-1, 2), np.full(80 * 60, PLANE_Z))
    # colour pixels whose plane point lies well inside the depth image must all have depth
    uvd, _ = DEPTH_CAM.project(D2C.inverse().transform(want_c))
    inside = np.all((uvd > 2) & (uvd < np.array([80, 60]) - 3), axis=1)
    assert inside.mean() > 0.5
    for d, T in zip(ds.database, Ts):
        pose_depth = Pose.from_cam_to_world(T)
        X = rng.normal(size=(5, 3))
        np.testing.assert_allclose(d.pose.transform(X), D2C.transform(pose_depth.transform(X)), atol=1e-9)
        xyz = d.load_xyz().reshape(-1, 3)
        want_w = d.pose.inverse().transform(want_c)
        ok = np.isfinite(xyz[:, 0])
        assert ok[inside].all()
        err = np.linalg.norm(xyz[ok] - want_w[ok], axis=1)
        assert err.max() < 2e-4  # depth quantisation (0.1 mm) and float32 only
    # reading depth at the same pixel (no registration) is measurably wrong: the test can fail
    same = rf.read_rgbd_frames(tmp_path, None, COLOR_CAM, COLOR_CAM, registered=True, depth_scale=DSCALE)
    xyz = same.database[0].load_xyz().reshape(-1, 3)
    want_w = ds.database[0].pose.inverse().transform(want_c)
    assert np.nanmax(np.linalg.norm(xyz - want_w, axis=1)) > 0.01


def test_registration_zbuffer_nearest_wins():
    cam = Camera(100.0, 100.0, 39.5, 29.5, 80, 60)
    depth = np.full((60, 80), 3.0)
    depth[20:40, 30:50] = 1.0
    X = rf.register_depth(depth, cam, cam, Pose(np.eye(3), [0.1, 0.0, 0.0]))
    z = X[..., 2]
    # the foreground square shifts by f*0.1/1 = 10 px; background (shift 3.3 px) behind it must lose
    np.testing.assert_allclose(z[20:40, 40:60], 1.0)
    assert np.all(np.isnan(z[21:39, 34:39]))  # disoccluded: no depth seen there
    np.testing.assert_allclose(z[:15, 10:70], 3.0)
    # every valid pixel lies on its own ray
    uv, _ = cam.project(X.reshape(-1, 3))
    ok = np.isfinite(z.reshape(-1))
    np.testing.assert_allclose(uv[ok], cam.pixel_grid().reshape(-1, 2)[ok], atol=1e-9)


def test_frames_selection_queries_scans_and_export(tmp_path):
    rng = np.random.default_rng(6)
    dep = np.round(plane_depth() * 1000).astype(np.uint16)
    Ts = [c2w(rng) for _ in range(6)]
    write_frames(tmp_path / "F", [dep] * 6, Ts, sub="", start=100)
    assert rf.parse_frame_range("100:106:2") == slice(100, 106, 2)
    assert rf.parse_frame_range(None) is None and rf.parse_frame_range("103") == slice(103, 104, 1)
    sel = rf.parse_frame_range("101::2")
    ds = rf.read_rgbd_frames(tmp_path / "F", sel, COLOR_CAM, DEPTH_CAM, D2C, floor="kitchen")
    assert [d.scan for d in ds.database] == ["frame-000101", "frame-000103", "frame-000105"]
    assert set(ds.scans) == {"frame-000101", "frame-000103", "frame-000105"}
    pts, cols = ds.scans["frame-000103"].load()
    xyz = ds.database[1].load_xyz().reshape(-1, 3)
    np.testing.assert_allclose(pts, xyz[np.isfinite(xyz[:, 0])])
    assert cols.shape == pts.shape and cols.dtype == np.uint8
    assert ds.floors == ["kitchen"]
    q = rf.read_rgbd_frames(tmp_path / "F", range(100, 102), COLOR_CAM, DEPTH_CAM, D2C, as_queries=True)
    assert [x.name for x in q.queries] == ["frame-000100.color.png", "frame-000101.color.png"]
    assert not q.database and q.queries[0].camera == COLOR_CAM
    np.testing.assert_allclose(q.queries[1].pose.matrix(), ds.database[0].pose.matrix())
    # one code path: export to the InLoc layout and read it back
    back = read_inloc_layout(export_dataset(ds, tmp_path / "L"))
    assert len(back.database) == 3 and len(back.scans) == 3
    for a, b in zip(ds.database, back.database):
        np.testing.assert_allclose(b.pose.matrix(), a.pose.matrix(), atol=1e-12)
        assert b.camera == a.camera
        np.testing.assert_allclose(b.load_xyz(), a.load_xyz(), atol=1e-6)


def test_frames_bad_inputs(tmp_path):
    rng = np.random.default_rng(7)
    dep = np.round(plane_depth() * 1000).astype(np.uint16)
    write_frames(tmp_path, [dep] * 4, [c2w(rng) for _ in range(4)])
    fd = tmp_path / "frames"
    args = (COLOR_CAM, DEPTH_CAM, D2C)
    (fd / "frame-000001.pose.txt").unlink()
    with pytest.raises(InLocError, match="frame-000001.pose.txt"):
        rf.read_rgbd_frames(tmp_path, range(0, 2), *args)
    T = np.eye(4)
    T[0, 3] = np.nan
    np.savetxt(fd / "frame-000002.pose.txt", T)
    with pytest.raises(InLocError, match="frame-000002.pose.txt"):
        rf.read_rgbd_frames(tmp_path, range(2, 3), *args)
    cv2.imwrite(str(fd / "frame-000003.depth.png"), (dep // 10).astype(np.uint8))
    with pytest.raises(InLocError, match="frame-000003.depth.png"):
        rf.read_rgbd_frames(tmp_path, range(3, 4), *args)
    cv2.imwrite(str(fd / "frame-000000.depth.png"), dep[:50])
    with pytest.raises(InLocError, match="frame-000000.depth.png"):
        rf.read_rgbd_frames(tmp_path, range(0, 1), *args)
    with pytest.raises(InLocError, match="no frames selected"):
        rf.read_rgbd_frames(tmp_path, range(50, 60), *args)
    with pytest.raises(InLocError, match="colour camera"):
        rf.read_rgbd_frames(tmp_path, range(0, 1), COLOR_CAM.scaled(40, 30), DEPTH_CAM, D2C)
    with pytest.raises(InLocError, match="missing-K.txt"):
        rf.parse_intrinsics(tmp_path / "missing-K.txt", 80, 60)
    with pytest.raises(InLocError):
        rf.parse_intrinsics("1,2,x,4", 80, 60)
    with pytest.raises(InLocError):
        rf.parse_frame_range("a:b")
    with pytest.raises(InLocError, match="not found"):
        rf.list_frames(tmp_path / "x")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InLocError, match="no frame-N"):
        rf.read_rgbd_frames(tmp_path / "empty", None, *args)


def test_iphone7_intrinsics_centred_and_scaled():
    from inloc.datasets.inloc_layout import iphone7_camera

    full = iphone7_camera()
    assert (full.fx, full.cx, full.cy) == (3136.0, 2015.5, 1511.5)  # image centre, (0,0)-pixel convention
    small = iphone7_camera(1600, 1200)
    assert small.fx == pytest.approx(3136 * 1600 / 4032) and (small.cx, small.cy) == (799.5, 599.5)
    portrait = iphone7_camera(1200, 1600)
    assert (portrait.width, portrait.height) == (1200, 1600) and portrait.cx == 599.5
    # field of view 65.57 deg, as in the paper
    assert np.degrees(2 * np.arctan(4032 / 2 / full.fx)) == pytest.approx(65.47, abs=0.15)
