"""Cameras, poses and pose errors: the one geometric convention of the package.

Convention (everywhere, converted only in dataset readers/writers):
  * a ``Pose`` holds ``R, t`` mapping WORLD -> CAMERA: ``X_cam = R @ X_world + t``;
  * camera axes: x right, y down, z forward (OpenCV / InLoc / COLMAP);
  * pixel coordinates: (u, v) with the centre of the top-left pixel at (0, 0);
  * quaternions are ``(w, x, y, z)``, Hamilton convention, of the world -> camera rotation,
    as in the benchmark submission format ``name qw qx qy qz tx ty tz``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InLocError


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with no distortion."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(vals)) or self.fx <= 0 or self.fy <= 0:
            raise InLocError(f"invalid camera intrinsics fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}")
        if self.width <= 0 or self.height <= 0:
            raise InLocError(f"invalid camera size {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Camera":
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise InLocError(f"intrinsic matrix must be 3x3, got shape {K.shape}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> "Camera":
        """Centred camera with horizontal field of view ``hfov_deg`` (square pixels)."""
        f = 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, width, height)

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera resampled to ``width x height`` (pixel-centre convention preserved)."""
        sx, sy = width / self.width, height / self.height
        return Camera(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, int(width), int(height)
        )

    def scaled_by(self, s: float) -> "Camera":
        return self.scaled(max(1, int(round(self.width * s))), max(1, int(round(self.height * s))))

    def project(self, X_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project Nx3 camera-frame points. Returns (Nx2 pixels, N depths); points behind get NaN pixels."""
        X = np.asarray(X_cam, dtype=float).reshape(-1, 3)
        z = X[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * X[:, 0] / z + self.cx
            v = self.fy * X[:, 1] / z + self.cy
        uv = np.stack([u, v], axis=1)
        uv[~(z > 0)] = np.nan
        return uv, z

    def backproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels (Nx2) with z-depth (N) -> Nx3 camera-frame points."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        d = np.asarray(depth, dtype=float).reshape(-1)
        x = (uv[:, 0] - self.cx) / self.fx
        y = (uv[:, 1] - self.cy) / self.fy
        return np.stack([x * d, y * d, d], axis=1)

    def bearings(self, uv: np.ndarray) -> np.ndarray:
        """Unit bearing vectors (Nx3) of pixels (Nx2)."""
        rays = self.backproject(uv, np.ones(len(np.asarray(uv).reshape(-1, 2))))
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def pixel_grid(self) -> np.ndarray:
        """HxWx2 array of (u, v) pixel coordinates."""
        u, v = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
        return np.stack([u, v], axis=-1)

    def angle_to_pixels(self, angle_deg: float) -> float:
        """Reprojection distance (px) at the image centre that subtends ``angle_deg``."""
        return float(np.sqrt(self.fx * self.fy) * np.tan(np.deg2rad(angle_deg)))


def _check_rotation(R: np.ndarray, what: str = "rotation") -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InLocError(f"{what} must be a finite 3x3 matrix, got shape {R.shape}")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise InLocError(f"{what} is not a proper rotation matrix (det={np.linalg.det(R):.4f})")
    return R


@dataclass(frozen=True)
class Pose:
    """Rigid transform WORLD -> CAMERA: ``X_cam = R @ X_world + t``."""

    R: np.ndarray
    t: np.ndarray
    # the unit quaternion this pose was made from (``from_qt``): ``quaternion`` returns it as given, so a
    # pose read back from a log or a worker's JSON writes the same digits (R -> q is not exact to the last bit)
    q_given: np.ndarray | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", _check_rotation(self.R))
        t = np.asarray(self.t, dtype=float).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise InLocError(f"translation must be 3 finite numbers, got {t}")
        object.__setattr__(self, "t", t)

    # constructors -------------------------------------------------------------------------
    @classmethod
    def identity(cls) -> "Pose":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, T_world_to_cam: np.ndarray) -> "Pose":
        T = np.asarray(T_world_to_cam, dtype=float)
        if T.shape not in ((4, 4), (3, 4)):
            raise InLocError(f"pose matrix must be 3x4 or 4x4, got shape {T.shape}")
        return cls(T[:3, :3], T[:3, 3])

    @classmethod
    def from_cam_to_world(cls, T_cam_to_world: np.ndarray) -> "Pose":
        """From a 4x4 camera-to-world matrix (e.g. 7-Scenes ``pose.txt``)."""
        T = np.asarray(T_cam_to_world, dtype=float)
        if T.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(T)):
            raise InLocError(f"camera-to-world matrix must be a finite 4x4, got shape {T.shape}")
        Rcw = _check_rotation(T[:3, :3], "camera-to-world rotation")
        return cls(Rcw.T, -Rcw.T @ T[:3, 3])

    @classmethod
    def from_qt(cls, q_wxyz: np.ndarray, t: np.ndarray) -> "Pose":
        q = np.asarray(q_wxyz, dtype=float).reshape(-1)
        n = np.linalg.norm(q)
        if q.shape != (4,) or not np.isfinite(n) or n < 1e-8:
            raise InLocError(f"invalid quaternion {q}")
        R = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        unit = q if abs(n - 1.0) <= 1e-12 else q / n
        return cls(R, t, unit if unit[0] >= 0 else -unit)

    @classmethod
    def from_center(cls, R: np.ndarray, center: np.ndarray) -> "Pose":
        """From world->camera rotation and camera centre in world coordinates."""
        R = _check_rotation(R)
        return cls(R, -R @ np.asarray(center, dtype=float).reshape(3))

    # accessors ------------------------------------------------------------------------------
    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def quaternion(self) -> np.ndarray:
        """(w, x, y, z) of R, with w >= 0."""
        if self.q_given is not None:
            return self.q_given.copy()
        x, y, z, w = Rotation.from_matrix(self.R).as_quat()
        q = np.array([w, x, y, z])
        return q if q[0] >= 0 else -q

    def matrix(self) -> np.ndarray:
        """4x4 world -> camera."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def cam_to_world(self) -> np.ndarray:
        return self.inverse().matrix()

    def inverse(self) -> "Pose":
        """The camera -> world transform, as a Pose object."""
        return Pose(self.R.T, -self.R.T @ self.t)

    def compose(self, other: "Pose") -> "Pose":
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def __matmul__(self, other: "Pose") -> "Pose":
        return self.compose(other)

    def transform(self, X_world: np.ndarray) -> np.ndarray:
        """World points (Nx3) -> camera frame."""
        return np.asarray(X_world, dtype=float).reshape(-1, 3) @ self.R.T + self.t


def project_points(pose: Pose, camera: Camera, X_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points -> (pixels Nx2, depths N); points behind the camera get NaN pixels."""
    return camera.project(pose.transform(X_world))


def backproject_depth(depth: np.ndarray, camera: Camera, pose: Pose | None = None) -> np.ndarray:
    """HxW z-depth map -> HxWx3 points (camera frame, or world frame if ``pose`` is given).

    Invalid depth (<= 0 or non-finite) gives NaN points.
    """
    depth = np.asarray(depth, dtype=float)
    if depth.shape != (camera.height, camera.width):
        raise InLocError(f"depth shape {depth.shape} does not match camera {camera.width}x{camera.height}")
    valid = np.isfinite(depth) & (depth > 0)
    X = camera.backproject(camera.pixel_grid().reshape(-1, 2), np.where(valid, depth, np.nan).reshape(-1))
    if pose is not None:
        X = (X - pose.t) @ pose.R  # R^T (X - t), row-vector form
    return X.reshape(camera.height, camera.width, 3)


def rotation_error_deg(R_ref: np.ndarray, R_est: np.ndarray) -> float:
    """Angle of R_ref^T R_est in degrees."""
    c = (np.trace(np.asarray(R_ref).T @ np.asarray(R_est)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_error(ref: Pose, est: Pose) -> tuple[float, float]:
    """(position error in metres between camera centres, rotation error in degrees)."""
    return float(np.linalg.norm(ref.center - est.center)), rotation_error_deg(ref.R, est.R)


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> Pose:
    """Pose of a camera at ``center`` looking at ``target``, image 'up' along world ``up``."""
    c = np.asarray(center, float)
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-8:
        raise InLocError("look_at: viewing direction parallel to up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Pose.from_center(np.stack([x, y, z]), c)
