"""Shared fixtures. ``tiny_building``: the synthetic ``tiny`` preset (seed 0), generated once per
test session into a temporary folder; returns the Path of its InLoc layout (read it with
``inloc.datasets.inloc_layout.read_inloc_layout``; rebuild the scene with
``inloc.datasets.synthetic.load_building`` to render arbitrary views)."""
from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_building(tmp_path_factory) -> Path:
    from inloc.datasets.synthetic import generate

    return generate("tiny", seed=0, out=tmp_path_factory.mktemp("synthetic") / "tiny", progress=False)
