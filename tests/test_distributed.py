"""dask.distributed execution gives the single-process results (LocalCluster of 2 workers)."""
from __future__ import annotations

import h5py
import numpy as np
import pytest

pytest.importorskip("dask.distributed")

from inloc.datasets.inloc_layout import read_inloc_layout  # noqa: E402
from inloc.datasets.model import Query  # noqa: E402
from inloc.distributed import build_database_distributed, client_for, localize_distributed  # noqa: E402
from inloc.geometry import pose_error  # noqa: E402


def test_distributed_build_and_localize_match_single_process(tiny_building, tiny_db, tiny_results, tmp_path):
    ds = read_inloc_layout(tiny_building)
    queries = [Query(q.name, q.image_path, q.camera) for q in ds.queries]
    with client_for(workers=2) as client:
        store = build_database_distributed(tiny_building, "default", tmp_path / "db", client, progress=False)
        res = localize_distributed(store.root, queries, client, results_path=tmp_path / "res.txt", progress=False)
    with h5py.File(store.global_path) as fa, h5py.File(tiny_db / "global.h5") as fb:
        assert np.allclose(fa["global"][()], fb["global"][()], atol=1e-5)
    assert [r.query for r in res] == [r.query for r in tiny_results]
    for a, b in zip(res, tiny_results):
        assert a.status == b.status, (a.query, a.reason, b.reason)
        if a.pose is not None and b.pose is not None:
            dp, dr = pose_error(a.pose, b.pose)
            assert dp < 0.02 and dr < 0.5  # RANSAC may draw differently in another process
    assert (tmp_path / "res.log.jsonl").is_file()
