"""Query pose from 2D-3D matches: lift database pixels to 3D, P3P LO-RANSAC (poselib).

Database match positions (database ORIGINAL pixels) read their world point from the database XYZ map
(nearest pixel, or bilinear with a nearest fallback where a neighbour is missing); NaN points are
dropped. poselib runs P3P in LO-RANSAC with the known query intrinsics; the inlier threshold is the
paper's angular one converted to pixels for the query focal length (``Camera.angle_to_pixels``).
Failures never raise: the estimate carries ``pose=None`` and a ``reason``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import poselib

from ..config import PnPConfig
from ..errors import InLocError
from ..geometry import Camera, Pose


@dataclass
class PoseEstimate:
    pose: Pose | None  # world -> camera, None on failure
    n_matches: int  # tentative 2D-2D matches given
    n_inliers: int
    inlier_ratio: float  # inliers / lifted 2D-3D correspondences (0 on failure)
    inlier_mask: np.ndarray  # (N,) bool over the lifted correspondences
    q_xy: np.ndarray  # (N, 2) query pixels of the lifted correspondences
    X: np.ndarray  # (N, 3) their world points
    reason: str | None  # None on success, else why it failed
    time_s: float
    lifted: np.ndarray | None = None  # (n_matches,) bool: which input matches got a 3D point

    @property
    def ok(self) -> bool:
        return self.pose is not None


def lift_points(db_xy: np.ndarray, xyz: np.ndarray, mode: str = "nearest") -> tuple[np.ndarray, np.ndarray]:
    """World points (M, 3) at database pixels ``db_xy`` (M, 2) and their validity (M,)."""
    xy = np.asarray(db_xy, np.float64).reshape(-1, 2)
    H, W = xyz.shape[:2]
    inside = (
        np.all(np.isfinite(xy), 1) & (xy[:, 0] > -0.5) & (xy[:, 0] < W - 0.5) & (xy[:, 1] > -0.5) & (xy[:, 1] < H - 0.5)
    )
    u = np.clip(np.rint(xy[:, 0]), 0, W - 1).astype(np.int64)
    v = np.clip(np.rint(xy[:, 1]), 0, H - 1).astype(np.int64)
    X = xyz[v, u].astype(np.float64)
    if mode == "bilinear":
        x = np.clip(xy[:, 0], 0, W - 1)
        y = np.clip(xy[:, 1], 0, H - 1)
        x0 = np.minimum(np.floor(x).astype(np.int64), max(W - 2, 0))
        y0 = np.minimum(np.floor(y).astype(np.int64), max(H - 2, 0))
        x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
        ax, ay = (x - x0)[:, None], (y - y0)[:, None]
        B = (
            (1 - ax) * (1 - ay) * xyz[y0, x0]
            + ax * (1 - ay) * xyz[y0, x1]
            + (1 - ax) * ay * xyz[y1, x0]
            + ax * ay * xyz[y1, x1]
        )
        ok = np.all(np.isfinite(B), 1)
        X[ok] = B[ok]  # where a neighbour is missing keep the nearest point
    elif mode != "nearest":
        raise InLocError(f"unknown XYZ interpolation {mode!r} (use 'nearest' or 'bilinear')")
    valid = inside & np.all(np.isfinite(X), 1)
    return X, valid


def camera_dict(camera: Camera) -> dict:
    """poselib camera description (same pixel convention: u = fx X/Z + cx)."""
    return {
        "model": "PINHOLE",
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [camera.fx, camera.fy, camera.cx, camera.cy],
    }


def pose_from_poselib(p) -> Pose:
    """poselib.CameraPose (world -> camera, q = wxyz, t) -> inloc Pose."""
    return Pose(np.asarray(p.R, float), np.asarray(p.t, float))


def estimate_pose(
    q_xy: np.ndarray, db_xy: np.ndarray, db_xyz: np.ndarray, query_camera: Camera, cfg: PnPConfig
) -> PoseEstimate:
    """P3P LO-RANSAC pose of the query from matches to one database image with world XYZ ``db_xyz``."""
    db_xy = np.asarray(db_xy, np.float64).reshape(-1, 2)
    db_xyz = np.asarray(db_xyz)
    if len(np.asarray(q_xy).reshape(-1, 2)) != len(db_xy):
        raise InLocError(
            f"estimate_pose: {len(np.asarray(q_xy).reshape(-1, 2))} query points but {len(db_xy)} database points"
        )
    if db_xyz.ndim != 3 or db_xyz.shape[2] != 3:
        raise InLocError(f"estimate_pose: database XYZ must be HxWx3, got shape {db_xyz.shape}")
    X, lifted = lift_points(db_xy, db_xyz, cfg.xyz_interpolation)
    X[~lifted] = np.nan
    return estimate_pose_points(q_xy, X, query_camera, cfg)


def estimate_pose_points(q_xy: np.ndarray, X: np.ndarray, query_camera: Camera, cfg: PnPConfig) -> PoseEstimate:
    """P3P LO-RANSAC pose from explicit 2D-3D correspondences; points with a NaN coordinate are dropped
    (``lifted`` marks the kept ones)."""
    t0 = time.perf_counter()
    q_xy = np.asarray(q_xy, np.float64).reshape(-1, 2)
    X = np.asarray(X, np.float64).reshape(-1, 3)
    if len(q_xy) != len(X):
        raise InLocError(f"estimate_pose: {len(q_xy)} query points but {len(X)} 3D points")
    M = len(q_xy)

    def fail(reason: str, qx=None, Xs=None, lifted=None) -> PoseEstimate:
        qx = np.zeros((0, 2)) if qx is None else qx
        Xs = np.zeros((0, 3)) if Xs is None else Xs
        return PoseEstimate(None, M, 0, 0.0, np.zeros(len(qx), bool), qx, Xs, reason, time.perf_counter() - t0, lifted)

    if M < cfg.min_matches:
        return fail(f"too few matches ({M} < {cfg.min_matches})")
    lifted = np.all(np.isfinite(X), 1)
    qx, X = q_xy[lifted], X[lifted]
    if len(qx) < cfg.min_matches:
        return fail(f"too few matches with 3D ({len(qx)} < {cfg.min_matches})", qx, X, lifted)
    ransac = {
        "max_reproj_error": query_camera.angle_to_pixels(cfg.threshold_deg),
        "max_iterations": int(cfg.max_iters),
        "min_iterations": int(min(cfg.min_iters, cfg.max_iters)),
        "success_prob": float(cfg.confidence),
    }
    bundle = {"max_iterations": int(cfg.refine_iters)}
    try:
        p, info = poselib.estimate_absolute_pose(qx, X, camera_dict(query_camera), ransac, bundle)
        inl = np.asarray(info.get("inliers", []), bool)
        pose = pose_from_poselib(p)
    except (RuntimeError, ValueError, InLocError) as e:  # degenerate input or a non-rotation
        return fail(f"ransac failed ({e})", qx, X, lifted)
    n_inl = int(inl.sum()) if inl.shape == (len(qx),) else 0
    if n_inl < 4:
        return fail(f"ransac failed ({n_inl} inliers)", qx, X, lifted)
    return PoseEstimate(pose, M, n_inl, n_inl / len(qx), inl, qx, X, None, time.perf_counter() - t0, lifted)
