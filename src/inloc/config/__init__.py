"""One typed configuration with named presets. Every threshold of the pipeline lives here.

Presets (``presets.py``):
  * ``paper``   - the authors' implementation (NetVLAD + VGG16 conv5/conv3 + DensePV); needs the
                  NetVLAD weights file (see ``inloc.features.vgg16``).
  * ``default`` - offline, no weights: DenseVLAD retrieval + dense RootSIFT grids + DensePV.
  * ``fast``    - ``default`` with fewer candidates and binarized dense features.

Modules: ``pipeline`` (one section per stage), ``serve`` (``inloc serve``), ``baselines`` (the paper's
comparison methods), ``root`` (``Config``: all sections, validation, JSON I/O, ``replace``), ``presets``.
Every section stays reachable from the one ``Config`` (``cfg.serve.port``, ``--set serve.port=8080``).
"""

from __future__ import annotations

from .baselines import BaselineConfig
from .pipeline import (
    AcceptanceConfig,
    DenseFeatureConfig,
    DenseVLADConfig,
    EvalConfig,
    HomographyConfig,
    ImageConfig,
    MatchingConfig,
    PnPConfig,
    PVConfig,
    QueryCameraConfig,
    RetrievalConfig,
    RetrievalGTConfig,
)
from .presets import PRESETS, get_config
from .root import REMOVED, Config
from .serve import ServeConfig

__all__ = [
    "AcceptanceConfig",
    "BaselineConfig",
    "Config",
    "DenseFeatureConfig",
    "DenseVLADConfig",
    "EvalConfig",
    "HomographyConfig",
    "ImageConfig",
    "MatchingConfig",
    "PnPConfig",
    "PRESETS",
    "PVConfig",
    "QueryCameraConfig",
    "REMOVED",
    "RetrievalConfig",
    "RetrievalGTConfig",
    "ServeConfig",
    "get_config",
]
