"""The synthetic building: an indoor dataset with exact ground truth, written in the InLoc layout.

from inloc.datasets.synthetic import generate, load_building, render_view
out = generate("tiny", seed=0, out="data/tiny")          # -> Path (InLoc layout)
b = load_building(out)                                    # rebuild the scene from out/synthetic/
rgb, depth = render_view(b.scan_scene("F1"), camera, pose)   # any view, pose floor -> camera
"""

from .config import PRESETS, QueryChanges, SynthConfig, get_preset
from .generate import (
    Building,
    QuerySpec,
    build_building,
    generate,
    load_building,
    make_query_specs,
    render_query,
    scan_pano,
)
from .render import Scene, cast, render_pano, render_view, render_view_full

__all__ = [
    "PRESETS",
    "Building",
    "QueryChanges",
    "QuerySpec",
    "Scene",
    "SynthConfig",
    "build_building",
    "cast",
    "generate",
    "get_preset",
    "load_building",
    "make_query_specs",
    "render_pano",
    "render_query",
    "render_view",
    "render_view_full",
    "scan_pano",
]
