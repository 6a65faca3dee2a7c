"""One typed configuration with named presets (``inloc.config.pipeline``)."""
from __future__ import annotations

from .pipeline import *  # noqa: F401,F403
from .pipeline import PRESETS, Config, get_config  # noqa: F401
