"""The named presets (``paper``, ``default``, ``fast``) and ``get_config``."""

from __future__ import annotations

from .. import configcheck
from ..errors import InLocError
from .root import Config


def _paper() -> Config:
    c = Config(name="paper")
    c.retrieval.method = "netvlad"
    c.dense.kind = "vgg16"
    c.dense.max_side = 1600
    c.homography.rerank_level = "fine"
    c.pnp.input = "homography_inliers"  # the authors hand P3P the homography inliers only
    c.dense.storage_dtype = "float32"
    # pv.render_scale stays auto: it gives exactly the paper's 1/8 (504x378) for 4032x3024 queries and
    # the same pixel count for smaller ones
    c.pv.point_source = "scan"  # the ONE scan behind the candidate's database image
    c.pv.min_mask_fraction = 0.0
    c.acceptance.enabled = False  # the paper always answers with the best pose
    # the authors verify the whole shortlist with RANSAC on every tentative and render every candidate
    c.homography.max_tentatives, c.homography.rerank_first = 0, 0
    c.pv.dedup_position_m = c.pv.dedup_rotation_deg = 0.0
    return c


def _fast() -> Config:
    c = Config(name="fast")
    c.retrieval.top_k = 30
    c.homography.rerank_top = 5
    c.dense.binarize = True
    # the 16/16 + 8/8 grids: ~3x cheaper per pair than the default 24x16 / 6x4 (RESULTS.md "DensePE")
    c.dense.coarse_bin, c.dense.fine_bin, c.dense.fine_stride = 16, 8, 8
    c.retrieval.densevlad.step = 6  # 0.17 vs 0.38 s per 640x480 image; same redkitchen R@5/R@10 (RESULTS.md)
    c.homography.rerank_first = 0  # 30 shortlisted: staging measured slower on the demo (RESULTS.md)
    c.pv.render_target_pixels = 320 * 240  # DensePV at 320x240: 2.5x fewer pixels (RESULTS.md "Query cost")
    return c


PRESETS = {"default": Config, "paper": _paper, "fast": _fast}


def get_config(name: str = "default") -> Config:
    """A fresh Config of a named preset, or loaded from a JSON file path."""
    if name in PRESETS:
        cfg = PRESETS[name]()
        configcheck.check(cfg)  # presets are made by attribute assignment: check them too
        return cfg
    if name.endswith(".json"):
        return Config.load(name)
    raise InLocError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)} or a .json file")
