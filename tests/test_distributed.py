"""dask.distributed execution gives the single-process results (LocalCluster of 2 workers)."""
from __future__ import annotations

import h5py
import numpy as np
import pytest

pytest.importorskip("dask.distributed")

from inloc.config import get_config  # noqa: E402
from inloc.datasets.inloc_layout import read_inloc_layout  # noqa: E402
from inloc.datasets.model import Dataset, Query  # noqa: E402
from inloc.distributed import build_database_distributed, client_for, localize_distributed  # noqa: E402
from inloc.geometry import pose_error  # noqa: E402
from inloc.localizer import build_database  # noqa: E402


def test_distributed_build_and_localize_match_single_process(tiny_building, tiny_db, tiny_results, tmp_path):
    ds = read_inloc_layout(tiny_building)
    sub = Dataset("sub", ds.database[:24], [], ds.scans)  # a subset keeps the test short
    cfg = get_config().replace(**{"retrieval.densevlad.vocab_size": 16})
    single = build_database(sub, cfg, tmp_path / "single", shard_size=8, progress=False)
    queries = [Query(q.name, q.image_path, q.camera) for q in ds.queries[:3]]
    with client_for(workers=2) as client:
        dist = build_database_distributed(sub, cfg, tmp_path / "dist", client, shard_size=8, progress=False)
        res = localize_distributed(tiny_db, queries, client, results_path=tmp_path / "res.txt", progress=False)
    assert dist.is_complete
    with h5py.File(dist.global_path) as fa, h5py.File(single.global_path) as fb:
        assert np.allclose(fa["global"][()], fb["global"][()], atol=1e-6)
    for i in range(3):
        assert dist.read_shard_globals(i)[0] == single.read_shard_globals(i)[0]
    assert [r.query for r in res] == [q.name for q in queries]
    for a, b in zip(res, tiny_results[:3]):
        assert a.status == b.status, (a.query, a.reason, b.reason)
        if a.pose is not None and b.pose is not None:
            dp, dr = pose_error(a.pose, b.pose)
            assert dp < 0.02 and dr < 0.5  # RANSAC may draw differently in another process
    assert (tmp_path / "res.log.jsonl").is_file() and (tmp_path / "res.txt").is_file()
