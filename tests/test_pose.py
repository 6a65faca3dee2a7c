"""DensePE pose: 2D-3D lifting, P3P LO-RANSAC (poselib), failure reasons, end to end on known geometry."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import skimage.data

from inloc.config import get_config
from inloc.errors import InLocError
from inloc.features.grids import extract_grids
from inloc.geometry import Camera, look_at, pose_error
from inloc.matching import match_coarse_to_fine, verify
from inloc.pose import estimate_pose, estimate_pose_points, lift_points
from inloc.pose.pnp import pose_from_poselib

CAM = Camera(500.0, 500.0, 319.5, 239.5, 640, 480)


def _random_scene(rng, n=400):
    pose = look_at(np.array([0.3, -0.2, -4.0]), np.array([0.0, 0.1, 0.0]), up=(0, -1, 0))
    X = rng.uniform([-2, -1.5, -1], [2, 1.5, 1], (n, 3))
    uv, z = CAM.project(pose.transform(X))
    return pose, X, uv


# ------------------------------------------------------------------------------ P3P LO-RANSAC
def test_p3p_recovers_known_pose_with_half_outliers():
    rng = np.random.default_rng(0)
    gt, X, uv = _random_scene(rng)
    uv = uv + rng.normal(0, 0.5, uv.shape)
    out = rng.random(len(X)) < 0.5
    uv[out] = rng.uniform([0, 0], [640, 480], (out.sum(), 2))  # 50 % outliers
    # the database pixel map: each point stored at a distinct pixel of an XYZ image
    xyz = np.full((40, 10, 3), np.nan, np.float32)
    xyz.reshape(-1, 3)[: len(X)] = X
    db_xy = np.stack(np.unravel_index(np.arange(len(X)), (40, 10))[::-1], 1).astype(float)
    est = estimate_pose(uv, db_xy, xyz, CAM, get_config().pnp)
    assert est.ok and est.reason is None
    dp, dr = pose_error(gt, est.pose)
    assert dp < 0.02 and dr < 0.2, (dp, dr)  # 0.5 px noise at 4 m: ~mm-level
    # inliers are (nearly) exactly the clean half; the 9 px threshold may admit a few lucky outliers
    assert est.inlier_mask[~out].mean() > 0.97
    assert est.inlier_mask[out].mean() < 0.05
    assert est.n_inliers == est.inlier_mask.sum() and abs(est.inlier_ratio - est.n_inliers / len(X)) < 1e-12


def test_poselib_pose_converted_world_to_camera():
    import poselib

    rng = np.random.default_rng(1)
    gt, X, uv = _random_scene(rng, 50)
    p, _ = poselib.estimate_absolute_pose(
        uv, X, {"model": "PINHOLE", "width": 640, "height": 480, "params": [500.0, 500.0, 319.5, 239.5]}, {}, {}
    )
    pose = pose_from_poselib(p)
    # poselib's q (wxyz) / t are world -> camera: same rotation, same quaternion, same projections
    assert np.allclose(pose.R, gt.R, atol=1e-6) and np.allclose(pose.t, gt.t, atol=1e-6)
    assert np.allclose(pose.quaternion, np.sign(p.q[0]) * np.asarray(p.q), atol=1e-6)
    uv2, _ = CAM.project(pose.transform(X))
    assert np.abs(uv2 - uv).max() < 1e-4


def test_failure_paths_return_reason():
    cfg = get_config().pnp
    xyz = np.zeros((10, 10, 3), np.float32)
    e = estimate_pose(np.zeros((3, 2)), np.zeros((3, 2)), xyz, CAM, cfg)
    assert e.pose is None and e.reason.startswith("too few matches") and e.n_matches == 3
    # every database point missing (NaN) or out of the image
    rng = np.random.default_rng(0)
    nan = np.full((10, 10, 3), np.nan, np.float32)
    e = estimate_pose(rng.uniform(0, 9, (50, 2)), rng.uniform(0, 9, (50, 2)), nan, CAM, cfg)
    assert e.pose is None and "3D" in e.reason and e.lifted is not None and not e.lifted.any()
    e = estimate_pose(rng.uniform(0, 9, (50, 2)), rng.uniform(20, 30, (50, 2)), xyz, CAM, cfg)
    assert e.pose is None and "3D" in e.reason
    # degenerate: all 3D points identical -> RANSAC finds nothing, no exception
    e = estimate_pose(rng.uniform(0, 600, (50, 2)), rng.uniform(0, 9, (50, 2)), xyz + 1.0, CAM, cfg)
    assert e.pose is None and e.reason.startswith("ransac failed") and e.time_s >= 0
    with pytest.raises(InLocError):
        estimate_pose(np.zeros((5, 2)), np.zeros((4, 2)), xyz, CAM, cfg)


def test_lift_points_nearest_and_bilinear():
    H, W = 20, 30
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    xyz = np.stack([u, 2 * v, u + v], -1)  # linear in the pixel: bilinear is exact
    xyz[5, 6] = np.nan
    pts = np.array([[3.3, 4.6], [10.0, 10.0], [6.2, 5.1], [29.4, 19.4], [-3.0, 2.0], [5.4, 5.4]])
    Xn, vn = lift_points(pts, xyz, "nearest")
    Xb, vb = lift_points(pts, xyz, "bilinear")
    assert vn.tolist() == [True, True, False, True, False, True]  # (6,5) is NaN, (-3,2) outside
    assert np.allclose(Xn[0], [3, 10, 8]) and np.allclose(Xb[0], [3.3, 9.2, 7.9])
    assert vb[2] == vn[2] and np.allclose(Xb[3], Xn[3])  # border: clipped, nearest point
    assert np.allclose(Xb[5], Xn[5])  # a NaN neighbour: bilinear falls back to the nearest pixel
    with pytest.raises(InLocError):
        lift_points(pts, xyz, "cubic")


# ------------------------------------------------------------------------------ end to end, known geometry
def _plane_scene(texture: np.ndarray, centers, targets, metres_per_px=0.004):
    """Views of a textured plane Z = 0 (texture pixel (c, r) at world (c*s, r*s, 0)); world XYZ per pixel."""
    S = np.diag([metres_per_px, metres_per_px, 1.0])
    views = []
    for c, t in zip(centers, targets):
        pose = look_at(np.asarray(c, float), np.asarray(t, float), up=(0, -1, 0))
        Hm = CAM.K @ np.stack([pose.R[:, 0], pose.R[:, 1], pose.t], 1) @ S  # texture px -> image
        img = cv2.warpPerspective(texture, Hm, (CAM.width, CAM.height), flags=cv2.INTER_LINEAR)
        tex = cv2.perspectiveTransform(CAM.pixel_grid().reshape(1, -1, 2), np.linalg.inv(Hm))[0]
        inside = np.all((tex >= 0) & (tex <= np.array(texture.shape[1::-1]) - 1), 1)
        xyz = np.concatenate([tex * metres_per_px, np.zeros((len(tex), 1))], 1).astype(np.float32)
        xyz[~inside] = np.nan
        views.append((img, xyz.reshape(CAM.height, CAM.width, 3), pose))
    return views


@pytest.fixture(scope="module")
def plane_views():
    tex = skimage.data.astronaut()
    centre = np.array([1.02, 1.02, 0.0])  # the 512 px texture spans 2.05 m
    return _plane_scene(
        tex, [centre + [0.0, 0.0, -1.5], centre + [0.35, -0.15, -1.35]], [centre, centre + [0.1, 0.05, 0.0]]
    )


@pytest.mark.parametrize("preset", ["default", "fast"])  # fast: binary 16/8 grids
def test_densepe_pose_on_textured_plane(plane_views, preset):
    (db_img, db_xyz, _), (q_img, _, q_gt) = plane_views
    cfg = get_config(preset)
    gq, gd = extract_grids(q_img, cfg.dense), extract_grids(db_img, cfg.dense)
    m = match_coarse_to_fine(gq, gd, cfg.matching)
    h = verify(m, gq.image_size, gd.image_size, len(gd.fine), cfg.homography)
    assert h.n_inliers > 0.5 * len(m)  # a plane: one homography explains most matches
    est = estimate_pose(m.q_xy, m.db_xy, db_xyz, CAM, cfg.pnp)
    assert est.ok, est.reason
    dp, dr = pose_error(q_gt, est.pose)
    # ~1.5 m away, f = 500: 1 px ~ 3 mm on the plane; refined matches are ~1-2 px accurate and
    # thousands of them average out, so a few cm / 1 deg leaves margin for the 0.35 m baseline
    assert dp < 0.03 and dr < 1.0, (dp, dr)
    assert est.inlier_ratio > 0.5


# ------------------------------------------------------------------------------ the tiny synthetic building
@pytest.fixture(scope="module")
def tiny(request):
    try:
        root = request.getfixturevalue("tiny_building")
    except pytest.FixtureLookupError:
        pytest.skip("tiny_building fixture (tests/conftest.py) not available")
    from inloc.datasets.inloc_layout import read_inloc_layout

    return read_inloc_layout(root)


def _coverage(q, d, cell: int = 20) -> float:
    """Fraction of the query's cells (GT pose) that receive a database 3D point: the view overlap."""
    from inloc.geometry import project_points

    X = d.load_xyz()[::4, ::4].reshape(-1, 3)
    X = X[np.isfinite(X).all(1)]
    uv, z = project_points(q.pose, q.camera, X)
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < q.camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < q.camera.height)
    cells = np.unique((uv[ok, 1] // cell) * 10_000 + uv[ok, 0] // cell)
    return len(cells) / (np.ceil(q.camera.width / cell) * np.ceil(q.camera.height / cell))


def test_tiny_building_pose_and_confuser_floor(tiny):
    cfg = get_config()

    # the query whose best database view overlaps it most (GT geometry), on a query floor
    def near(q, d):  # cheap pre-filter before reading XYZ: same floor, close by, similar viewing direction
        return (
            d.floor == q.floor
            and np.linalg.norm(d.pose.center - q.pose.center) < 3.0
            and d.pose.R[2] @ q.pose.R[2] > 0.7
        )

    best = max(
        (
            (_coverage(q, d), qi, di)
            for qi, q in enumerate(tiny.queries)
            for di, d in enumerate(tiny.database)
            if near(q, d)
        ),
        key=lambda t: t[0],
    )
    q, d = tiny.queries[best[1]], tiny.database[best[2]]
    assert best[0] > 0.6
    gq, gd = extract_grids(q.load_image(), cfg.dense), extract_grids(d.load_image(), cfg.dense)
    m = match_coarse_to_fine(gq, gd, cfg.matching)
    h = verify(m, gq.image_size, gd.image_size, len(gd.fine), cfg.homography)
    est = estimate_pose(m.q_xy, m.db_xy, d.load_xyz(), q.camera, cfg.pnp)
    assert est.ok, est.reason
    dp, dr = pose_error(q.pose, est.pose)
    # exact synthetic intrinsics and XYZ; errors come from match noise (~1 px at 320 px, f ~ 250: 1 px is
    # ~0.2 deg and ~1 cm at 3 m) over hundreds of inliers -> measured 1-2 cm / < 0.5 deg; bound 5 cm / 1.5 deg
    assert dp < 0.05 and dr < 1.5, (q.name, d.name, dp, dr)
    print(
        f"tiny: {q.name} <-> {d.name}: {len(m)} matches, {h.n_inliers} H-inliers, {est.n_inliers} PnP "
        f"inliers ({est.inlier_ratio:.2f}), error {dp * 100:.1f} cm / {dr:.2f} deg"
    )
    # the confuser floors (same look: ceiling tiles, wall paint) give fewer homography inliers than the
    # right view, for every confuser cutout at the same pitch and a yaw within 30 deg
    yaw, pitch = (int(v) for v in Path(d.name).stem.rsplit("_", 2)[1:])

    def similar(c):
        cy, cp = (int(v) for v in Path(c.name).stem.rsplit("_", 2)[1:])
        return cp == pitch and min(abs(cy - yaw), 360 - abs(cy - yaw)) <= 30

    confusers = [c for c in tiny.database if c.floor not in tiny.query_floors and similar(c)]
    assert len(confusers) >= 3
    for c in confusers:
        gc = extract_grids(c.load_image(), cfg.dense)
        hc = verify(
            match_coarse_to_fine(gq, gc, cfg.matching), gq.image_size, gc.image_size, len(gc.fine), cfg.homography
        )
        assert hc.n_inliers < h.n_inliers, (c.name, hc.n_inliers, h.n_inliers)


def test_pose_from_explicit_points_equals_xyz_map_lookup():
    rng = np.random.default_rng(3)
    gt, X, uv = _random_scene(rng, 200)
    uv = uv + rng.normal(0, 0.5, uv.shape)
    X = X.copy()
    X[::7] = np.nan  # points without 3D are dropped
    xyz = X.reshape(20, 10, 3).astype(np.float32)
    db_xy = np.stack(np.unravel_index(np.arange(len(X)), (20, 10))[::-1], 1).astype(float)
    cfg = get_config().pnp
    a = estimate_pose(uv, db_xy, xyz, CAM, cfg)
    b = estimate_pose_points(uv, X.astype(np.float32), CAM, cfg)
    assert a.ok and b.ok
    assert np.array_equal(a.lifted, b.lifted) and a.lifted.sum() == len(X) - len(X[::7])
    assert a.n_inliers == b.n_inliers
    assert np.allclose(a.pose.matrix(), b.pose.matrix(), atol=1e-6)
    assert pose_error(gt, b.pose)[0] < 0.02
    with pytest.raises(InLocError):
        estimate_pose_points(uv, X[:-1], CAM, cfg)
