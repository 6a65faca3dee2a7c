"""The pieces split out of the localizer (issue 25): pose de-duplication, the progressive search, the Store's
own layout, the shared batch path and the coarse-cells LRU."""

from __future__ import annotations

import json

import numpy as np
import pytest

from inloc.batch import run_batch
from inloc.config import AcceptanceConfig, Config, HomographyConfig, PVConfig
from inloc.datasets.model import Query
from inloc.geometry import Camera, Pose
from inloc.results import LocalizationResult
from inloc.runlog import TASK_FAILED, read_log
from inloc.search import ProgressiveSearch, Stage
from inloc.store import Store
from inloc.verify.acceptance import CandidateEvidence, Decision
from inloc.verify.pv import dedup_poses


def _pose(x: float, yaw_deg: float = 0.0) -> Pose:
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return Pose(R, np.array([x, 0.0, 0.0]))


# ----------------------------------------------------------------------------------- dedup_poses
def test_dedup_poses_shares_agreeing_poses_of_the_same_floor():
    cfg = PVConfig(dedup_position_m=0.05, dedup_rotation_deg=2.0)
    poses = {0: _pose(0.0), 1: _pose(0.01), 2: _pose(0.0, 5.0), 3: _pose(0.02), 4: None, 5: _pose(1.0), 6: _pose(1.03)}
    floors = {0: "a", 1: "a", 2: "a", 3: "b", 4: "a", 5: "a", 6: "a"}
    render, share = dedup_poses([1, 2, 3, 4, 5, 6], [0], poses, floors, cfg)
    # 1 agrees with the scored 0; 2 is turned 5 degrees; 3 is on another floor; 4 has no pose; 6 agrees with
    # 5, which is rendered in this call (earlier candidates to render count too)
    assert render == [2, 3, 4, 5] and share == {1: 0, 6: 5}
    # off: everything is rendered
    off = PVConfig(dedup_position_m=0.0, dedup_rotation_deg=2.0)
    assert dedup_poses([1, 2, 3], [0], poses, floors, off) == ([1, 2, 3], {})
    # the first agreeing candidate is the representative: the scored ones first, in their order
    render, share = dedup_poses([3], [1, 0], {**poses, 3: _pose(0.005)}, {**floors, 3: "a"}, cfg)
    assert render == [] and share == {3: 1}


# ---------------------------------------------------------------------------- ProgressiveSearch
def _decision(accepted: bool, n_agreeing: int) -> Decision:
    return Decision(accepted, 0, None if accepted else "weak", {"n_agreeing": n_agreeing})


def test_progressive_search_stages_and_stop_rule():
    s = ProgressiveSearch.of(HomographyConfig(rerank_first=30, early_top=10, early_min_agreeing=3))
    assert s.stages(100) == [Stage(30, 10, False), Stage(100, None, True)]
    assert s.stages(30) == [Stage(30, None, True)] and s.stages(12) == [Stage(12, None, True)]
    assert ProgressiveSearch.of(HomographyConfig(rerank_first=0)).stages(100) == [Stage(100, None, True)]
    head, final = s.stages(100)
    assert s.stops(final, _decision(False, 0))  # the last stage always ends the search
    assert not s.stops(head, _decision(False, 5))  # rejected: go on
    assert not s.stops(head, _decision(True, 2))  # accepted, but too few agreeing candidates
    assert s.stops(head, _decision(True, 3))


def test_progressive_search_skips_head_densepv_without_an_agreeing_group():
    acc = AcceptanceConfig()
    s = ProgressiveSearch.of(HomographyConfig(rerank_first=5, early_min_agreeing=2))
    head, final = s.stages(20)

    def ev(*poses):
        return [
            CandidateEvidence(p, 100, 0.5, 0.0, 0.5, f"db{i}", "f", db_pose=_pose(10.0 * i), scan=f"s{i}")
            for i, p in enumerate(poses)
        ]

    calls = []

    def lazy(e):
        return lambda: calls.append(1) or e

    apart = ev(_pose(0.0), _pose(5.0), None)
    together = ev(_pose(0.0), _pose(0.01), None)
    assert not s.worth_scoring(head, lazy(apart), acc)
    assert s.worth_scoring(head, lazy(together), acc)
    assert s.worth_scoring(final, lazy(apart), acc) and len(calls) == 2  # the final stage: always, unasked


# ------------------------------------------------------------------------------- Store layout
def test_store_reads_an_old_style_store_without_shard_size(tiny_db, tmp_path):
    """A store written as the old build wrote it (build.json with shard_size, config.json with options
    removed since) is read by index alone: the Store finds each image's shard itself."""
    src = Store(tiny_db)
    n = 5
    store = Store(tmp_path / "old")
    (store.root / "features").mkdir(parents=True)
    names = [r["name"] for r in src.read_names()][:n]
    for s in range(0, n, 2):  # shards of 2 images: images 2..4 are not in shard 0
        store.write_shard(
            s // 2,
            [
                (names[i], src.read_grids(i), np.zeros(4, np.float32), src.read_fine_xyz(i))
                for i in range(s, min(n, s + 2))
            ],
        )
    (store.root / "build.json").write_text(json.dumps({"shard_size": 2, "n_images": n, "source": False}))
    cfg = json.loads(src.config_path.read_text())
    cfg["matching"].update(coarse_batch=1, coarse_gemm="numpy")
    cfg["homography"]["prune"] = False
    store.config_path.write_text(json.dumps(cfg))
    assert store.shard_size == 2
    assert isinstance(store.read_config(), Config)  # removed keys holding the kept behaviour are dropped
    cfg["homography"]["prune"] = True
    with pytest.raises(Exception, match="removed"):
        Config.from_dict(cfg)  # any other value is refused, naming the removal
    for i in range(n):
        a, b = src.read_grids(i), store.read_grids(i)
        for f in ("coarse", "fine", "coarse_valid", "fine_valid"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), (i, f)
        assert np.array_equal(src.read_fine_xyz(i), store.read_fine_xyz(i), equal_nan=True)
        assert store.fine_cells(i) == src.fine_cells(i) == len(a.fine)
    with pytest.raises(Exception):
        store.read_grids(n + 1)  # shard 3 does not exist
    store.close()
    src.close()


# ------------------------------------------------------------------------------- batch path
def test_run_batch_logs_resumes_and_writes_whatever_the_backend(tmp_path):
    cam = Camera(500.0, 500.0, 320.0, 240.0, 640, 480)
    queries = [Query(f"q{i}.jpg", tmp_path / f"q{i}.jpg", cam) for i in range(4)]
    seen: list[list[str]] = []

    def backend(todo):  # results out of order; q2's task dies; q1 is localized
        seen.append([q.name for q in todo])
        for q in reversed(todo):
            if q.name == "q2.jpg" and len(seen) == 1:
                yield LocalizationResult(q.name, "failed", reason="lost", evidence={TASK_FAILED: True})
            elif q.name == "q1.jpg":
                yield LocalizationResult(q.name, "localized", pose=_pose(1.0), db_name="db")
            else:
                yield LocalizationResult(q.name, "rejected", reason="weak")

    out = tmp_path / "res.txt"
    res = run_batch(queries, backend, Config(), out, progress=False)
    assert [r.query for r in res] == [q.name for q in queries]  # query order, not completion order
    assert [r.query for r in read_log(out.with_suffix(".log.jsonl"))] == ["q3.jpg", "q2.jpg", "q1.jpg", "q0.jpg"]
    assert "q1.jpg" in out.read_text() and "q0.jpg" not in out.read_text()  # localized ones only
    assert out.with_suffix(".config.json").is_file()
    again = run_batch(queries, backend, Config(), out, progress=False)
    assert seen[1] == ["q2.jpg"]  # resumed: only the task that died
    assert again[2].status == "rejected" and again[1].status == "localized"

    closed = []

    def interrupted(todo):
        try:
            yield LocalizationResult(todo[0].name, "rejected")
            raise KeyboardInterrupt
        finally:
            closed.append(True)

    with pytest.raises(KeyboardInterrupt):
        run_batch(queries, interrupted, Config(), tmp_path / "r2.txt", progress=False)
    assert closed and len(read_log(tmp_path / "r2.log.jsonl")) == 1 and not (tmp_path / "r2.txt").exists()


# ------------------------------------------------------------------------------- coarse cache
def test_coarse_cells_cache_is_byte_bounded_lru():
    from inloc.matching.coarse_cache import CoarseCellsCache
    from inloc.matching.coarse_to_fine import CoarseCells

    def cells(i):
        return CoarseCells(np.arange(10), np.full((10, 4), i, np.float32), np.zeros((10, 2), np.float32), (8, 8))

    one = cells(0).nbytes()
    cache = CoarseCellsCache()
    loads = []
    get = lambda i: cache.get(i, lambda: loads.append(i) or cells(i), 2 * one)  # noqa: E731
    get(0), get(1), get(0), get(2)  # 1 is the least recently used when 2 comes in
    assert list(cache.cells) == [0, 2] and cache.nbytes == 2 * one and loads == [0, 1, 2]
    assert get(0).desc[0, 0] == 0 and loads == [0, 1, 2]
    tiny = CoarseCellsCache()
    tiny.get(5, lambda: cells(5), 0)
    assert list(tiny.cells) == [5]  # one entry always stays
