"""Pose/camera conventions: round trips, projection consistency, errors, bad input."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from inloc.errors import InLocError
from inloc.geometry import Camera, Pose, backproject_depth, look_at, pose_error, project_points


def random_pose(rng) -> Pose:
    return Pose(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3) * 3)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def test_pose_matrix_quaternion_round_trips(rng):
    for _ in range(20):
        p = random_pose(rng)
        q = Pose.from_matrix(p.matrix())
        np.testing.assert_allclose(q.R, p.R, atol=1e-12)
        np.testing.assert_allclose(q.t, p.t, atol=1e-12)
        c2w = Pose.from_cam_to_world(p.cam_to_world())
        np.testing.assert_allclose(c2w.matrix(), p.matrix(), atol=1e-12)
        qt = Pose.from_qt(p.quaternion, p.t)
        np.testing.assert_allclose(qt.R, p.R, atol=1e-12)
        assert p.quaternion[0] >= 0 and np.isclose(np.linalg.norm(p.quaternion), 1)
        # -q is the same rotation
        np.testing.assert_allclose(Pose.from_qt(-p.quaternion, p.t).R, p.R, atol=1e-12)


def test_quaternion_written_back_is_the_one_read(rng):
    """A pose read from its quaternion (a log, a worker's JSON) writes the same digits: R -> q is not exact
    to the last bit, so without this a batch's results file differed from the single-process one."""
    changed = 0
    for _ in range(200):
        p = random_pose(rng)
        q = p.quaternion
        changed += not np.array_equal(Pose.from_qt(q, p.t).R, p.R) or not np.array_equal(
            Pose(Pose.from_qt(q, p.t).R, p.t).quaternion, q
        )
        assert np.array_equal(Pose.from_qt(q, p.t).quaternion, q)
        assert np.array_equal(Pose.from_qt(-q, p.t).quaternion, q)  # sign convention w >= 0 kept
    assert changed > 0  # the round trip through R does change bits: the test exercises that case
    u = Pose.from_qt([2.0, 0, 0, 0], [0, 0, 0]).quaternion  # a non-unit quaternion comes back normalised
    assert np.array_equal(u, [1.0, 0, 0, 0])


def test_quaternion_convention_is_wxyz_hamilton():
    # 90 deg about z: q = (cos45, 0, 0, sin45); maps x -> y
    p = Pose.from_qt([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], [0, 0, 0])
    np.testing.assert_allclose(p.R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_compose_inverse_transform_center(rng):
    a, b = random_pose(rng), random_pose(rng)
    X = rng.normal(size=(10, 3))
    np.testing.assert_allclose((a @ b).transform(X), a.transform(b.transform(X)), atol=1e-12)
    ident = a @ a.inverse()
    np.testing.assert_allclose(ident.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(ident.t, 0, atol=1e-12)
    np.testing.assert_allclose(a.transform(a.center[None]), 0, atol=1e-12)  # centre maps to origin


def test_project_backproject_consistency(rng):
    cam = Camera(500, 480, 319.5, 239.5, 640, 480)
    pose = random_pose(rng)
    uv = rng.uniform([0, 0], [639, 479], size=(50, 2))
    d = rng.uniform(0.5, 10, size=50)
    Xc = cam.backproject(uv, d)
    Xw = pose.inverse().transform(Xc)
    uv2, z = project_points(pose, cam, Xw)
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(z, d, atol=1e-9)
    b = cam.bearings(uv)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1)
    np.testing.assert_allclose(np.cross(b, Xc), 0, atol=1e-9)  # bearing parallel to the point
    # points behind the camera get NaN pixels
    uvb, _ = cam.project(np.array([[0.0, 0.0, -1.0]]))
    assert np.all(np.isnan(uvb))


def test_backproject_depth_map_reprojects_to_own_pixels(rng):
    cam = Camera(60, 60, 31.5, 23.5, 64, 48)
    pose = random_pose(rng)
    depth = rng.uniform(1, 4, size=(48, 64))
    depth[5, 7] = 0  # invalid
    X = backproject_depth(depth, cam, pose)
    assert np.all(np.isnan(X[5, 7]))
    ok = np.isfinite(X[..., 0])
    uv, z = project_points(pose, cam, X[ok])
    np.testing.assert_allclose(uv, cam.pixel_grid()[ok], atol=1e-9)
    np.testing.assert_allclose(z, depth[ok], atol=1e-9)
    with pytest.raises(InLocError):
        backproject_depth(depth[:10], cam)


def test_scaled_camera_keeps_pixel_centre_convention():
    cam = Camera(100, 100, 49.5, 39.5, 100, 80)
    half = cam.scaled(50, 40)
    X = np.array([[0.3, -0.2, 2.0], [0.0, 0.0, 1.0]])
    uv, _ = cam.project(X)
    uvh, _ = half.project(X)
    np.testing.assert_allclose(uvh, (uv + 0.5) * 0.5 - 0.5, atol=1e-12)
    assert (half.cx, half.cy) == (24.5, 19.5)  # the image centre stays the image centre


def test_pose_error_hand_computed():
    ref = Pose.identity()
    R = Rotation.from_euler("z", 7, degrees=True).as_matrix()
    est = Pose.from_center(R, [3.0, 4.0, 0.0])
    dp, dr = pose_error(ref, est)
    assert dp == pytest.approx(5.0)
    assert dr == pytest.approx(7.0)


def test_look_at_centres_target():
    cam = Camera(100, 100, 50, 40, 101, 81)
    p = look_at([1, 2, 3], [4, -1, 2])
    uv, z = project_points(p, cam, np.array([[4.0, -1.0, 2.0]]))
    np.testing.assert_allclose(uv[0], [50, 40], atol=1e-9)
    assert z[0] > 0
    # image 'up' (-y) points along world +z
    assert (p.R.T @ [0, -1, 0])[2] > 0


@pytest.mark.parametrize(
    "bad",
    [
        lambda: Pose(np.eye(3), [0, np.nan, 0]),
        lambda: Pose(np.eye(3), [0, np.inf, 0]),
        lambda: Pose(np.diag([1.0, 1.0, -1.0]), [0, 0, 0]),
        lambda: Pose(np.ones((3, 3)), [0, 0, 0]),
        lambda: Pose.from_qt([0, 0, 0, 0], [0, 0, 0]),
        lambda: Pose.from_cam_to_world(np.full((4, 4), np.nan)),
        lambda: Camera(0, 1, 0, 0, 10, 10),
        lambda: Camera(1, 1, np.nan, 0, 10, 10),
        lambda: Camera(1, 1, 0, 0, 0, 10),
        lambda: Camera.from_K(np.eye(2), 10, 10),
    ],
)
def test_bad_geometry_raises(bad):
    with pytest.raises(InLocError):
        bad()
