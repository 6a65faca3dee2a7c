"""inloc: large-scale indoor visual localization (InLoc, Taira et al., CVPR 2018)."""
from .errors import InLocError
from .geometry import Camera, Pose, pose_error

__all__ = ["Camera", "InLocError", "Pose", "pose_error"]
__version__ = "0.1.0"
