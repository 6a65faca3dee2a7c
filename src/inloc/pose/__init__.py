"""DensePE pose: 2D-3D lifting and P3P LO-RANSAC (poselib)."""

from .pnp import PoseEstimate, estimate_pose, estimate_pose_points, lift_points

__all__ = ["PoseEstimate", "estimate_pose", "estimate_pose_points", "lift_points"]
