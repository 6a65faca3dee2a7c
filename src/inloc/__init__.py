"""inloc: large-scale indoor visual localization (InLoc, Taira et al., CVPR 2018).

from inloc import Localizer, build_database
store = build_database("building/", "default", "db/")
result = Localizer("db/").localize(query)
"""

from .build import build_database
from .config import Config, get_config
from .errors import InLocError
from .geometry import Camera, Pose, pose_error
from .localizer import Localizer
from .results import CandidateResult, LocalizationResult
from .runlog import read_log

__all__ = [
    "Camera",
    "CandidateResult",
    "Config",
    "InLocError",
    "LocalizationResult",
    "Localizer",
    "Pose",
    "build_database",
    "get_config",
    "pose_error",
    "read_log",
]
__version__ = "0.1.0"
