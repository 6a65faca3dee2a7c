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


@pytest.fixture(scope="session")
def tiny_db(tiny_building, tmp_path_factory) -> Path:
    """The tiny building's database, built once with the default preset."""
    from inloc import build_database

    return build_database(tiny_building, "default", tmp_path_factory.mktemp("db") / "tiny", progress=False).root


@pytest.fixture(scope="session")
def tiny_results(tiny_building, tiny_db):
    """Default-preset localization results of every tiny query (query order)."""
    from inloc import Localizer
    from inloc.datasets.inloc_layout import read_inloc_layout
    from inloc.datasets.model import Query

    ds = read_inloc_layout(tiny_building)
    loc = Localizer(tiny_db)
    return loc.localize_batch([Query(q.name, q.image_path, q.camera) for q in ds.queries], progress=False)
