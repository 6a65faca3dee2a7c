"""End-to-end: build a database of the tiny synthetic building, localize its queries, CLI, resume."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from inloc import LocalizationResult, Localizer, build_database, read_log
from inloc.config import get_config
from inloc.datasets.inloc_layout import read_inloc_layout
from inloc.datasets.model import Dataset, Query
from inloc.errors import InLocError
from inloc.evaluation.metrics import evaluate


def _recall(estimates, ds, m=0.25, deg=10.0) -> float:
    rep = evaluate(estimates, ds.reference_poses(), None, get_config().evaluation)
    return rep.overall.recall[(m, deg)]


def test_default_localizes_majority_and_beats_retrieval(tiny_building, tiny_db, tiny_results):
    ds = read_inloc_layout(tiny_building)
    db = ds.db_by_name()
    loc_est = {r.query: (r.pose if r.localized else None) for r in tiny_results}
    top1 = {r.query: db[r.shortlist[0][0]].pose for r in tiny_results if r.shortlist}
    r_loc, r_top1 = _recall(loc_est, ds), _recall(top1, ds)
    # tiny queries stand 0.5-1.5 m from the scans, so the top-1 database pose is (almost) never within
    # 0.25 m, while dense matching + PnP recovers the pose: a clear majority must be right.
    assert r_loc > 0.5, [(r.query, r.status, r.reason) for r in tiny_results]
    assert r_loc > r_top1
    for r in tiny_results:
        assert r.status in ("localized", "rejected", "failed")
        assert set(r.timings) >= {"retrieval", "matching", "pnp", "pv", "total"} or r.status == "failed"
        if r.localized:
            assert r.candidates and r.db_name and r.inlier_q_xy is not None and len(r.inlier_q_xy) > 0


def test_result_json_round_trip(tiny_results):
    r = tiny_results[0]
    back = LocalizationResult.from_json(json.loads(json.dumps(r.to_json())))
    assert back.query == r.query and back.status == r.status and back.db_name == r.db_name
    assert len(back.candidates) == len(r.candidates)
    if r.pose is not None:
        assert np.allclose(back.pose.matrix(), r.pose.matrix(), atol=1e-9)


def test_acceptance_replays_from_the_log(tiny_building, tiny_results):
    """Every candidate's acceptance evidence is in the JSON log: ``decide`` on the logged candidates gives
    the logged decision (so thresholds can be swept offline), and the database views are the real ones."""
    from inloc.verify.acceptance import decide

    db = read_inloc_layout(tiny_building).db_by_name()
    cfg = get_config().acceptance
    for r in tiny_results:
        back = LocalizationResult.from_json(json.loads(json.dumps(r.to_json())))
        if not back.candidates:
            continue
        d = decide([c.evidence() for c in back.candidates], cfg)
        assert ("localized" if d.accepted else "rejected") == r.status and d.reason == r.reason
        assert back.candidates[d.best_index].db_name == r.db_name
        for c in back.candidates:
            assert np.allclose(c.db_pose.matrix(), db[c.db_name].pose.matrix(), atol=1e-6)
            assert c.db_floor == db[c.db_name].floor and c.db_scan == db[c.db_name].scan
            assert 0.0 <= c.inlier_coverage <= 1.0 and 0.0 <= c.inlier_hull <= 1.0
            assert (c.inlier_coverage > 0) == (c.pose is not None and c.n_inliers > 0)
    best = [r.candidates[[c.db_name for c in r.candidates].index(r.db_name)] for r in tiny_results if r.db_name]
    assert any(c.inlier_coverage > 0.1 and c.pv_mask_fraction > 0.1 for c in best)


def test_corrupt_query_fails_alone(tiny_building, tiny_db, tmp_path):
    ds = read_inloc_layout(tiny_building)
    good = ds.queries[0]
    bad_path = tmp_path / "broken.jpg"
    bad_path.write_bytes(good.image_path.read_bytes()[:500])  # truncated JPEG
    queries = [Query("broken.jpg", bad_path, good.camera), Query(good.name, good.image_path, good.camera)]
    out = tmp_path / "res.txt"
    res = Localizer(tiny_db).localize_batch(queries, out, progress=False)
    assert res[0].status == "failed" and "broken.jpg" in res[0].reason
    assert res[1].status in ("localized", "rejected")
    names = [line.split()[0] for line in out.read_text().splitlines()]
    assert "broken.jpg" not in names
    log = read_log(out.with_suffix(".log.jsonl"))
    assert [r.query for r in log] == ["broken.jpg", good.name]
    assert out.with_suffix(".config.json").is_file()


def test_wrong_intrinsics_size_is_a_failure_record(tiny_building, tiny_db):
    ds = read_inloc_layout(tiny_building)
    q = ds.queries[0]
    cam = q.camera.scaled(q.camera.width * 2, q.camera.height * 2)
    r = Localizer(tiny_db).localize(Query(q.name, q.image_path, cam))
    assert r.status == "failed" and "intrinsics" in r.reason


@pytest.mark.slow
def test_resumed_build_equals_uninterrupted(tiny_building, tmp_path):
    full = read_inloc_layout(tiny_building)
    sub = Dataset("sub", full.database[:24], [], full.scans)
    cfg = get_config().replace(**{"retrieval.densevlad.vocab_size": 16})
    a = build_database(sub, cfg, tmp_path / "a", shard_size=8, progress=False)
    b = build_database(sub, cfg, tmp_path / "b", shard_size=8, progress=False, max_shards=1)
    assert not b.is_complete and b.shard_path(0).is_file() and not b.shard_path(1).is_file()
    with pytest.raises(InLocError, match="unfinished"):
        Localizer(b.root, dataset=sub)
    b = build_database(sub, cfg, tmp_path / "b", shard_size=8, progress=False)
    assert b.is_complete
    with h5py.File(a.global_path) as fa, h5py.File(b.global_path) as fb:
        assert np.array_equal(fa["global"][()], fb["global"][()])
    for i in range(3):
        na, ra = a.read_shard_globals(i)
        nb, rb = b.read_shard_globals(i)
        assert na == nb and np.array_equal(ra, rb)
    assert not list((tmp_path / "b").rglob("*.tmp"))


def test_build_refuses_other_feature_settings(tiny_building, tmp_path):
    full = read_inloc_layout(tiny_building)
    sub = Dataset("sub", full.database[:8], [], full.scans)
    cfg = get_config().replace(**{"retrieval.densevlad.vocab_size": 8})
    build_database(sub, cfg, tmp_path / "a", shard_size=8, progress=False, max_shards=0)
    with pytest.raises(InLocError, match="different feature settings"):
        build_database(sub, cfg.replace(**{"dense.fine_bin": cfg.dense.fine_bin + 2}), tmp_path / "a", progress=False)


def test_empty_database_is_an_error(tmp_path):
    with pytest.raises(InLocError, match="empty"):
        build_database(Dataset("empty", []), "default", tmp_path / "x", progress=False)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "inloc.cli", *args], capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_cli_localize_evaluate_report(tiny_building, tiny_db, tmp_path):
    out = tmp_path / "res.txt"
    q = _cli("localize", str(tiny_db), "--queries", str(tiny_building), "--out", str(out))
    assert q.returncode == 0, q.stderr
    assert out.is_file() and out.with_suffix(".log.jsonl").is_file()
    e = _cli("evaluate", "--results", str(out), "--reference", str(tiny_building))
    assert e.returncode == 0, e.stderr
    assert "0.25" in e.stdout
    r = _cli(
        "report",
        str(tiny_db),
        "--log",
        str(out.with_suffix(".log.jsonl")),
        "--reference",
        str(tiny_building),
        "--out",
        str(tmp_path / "report"),
    )
    assert r.returncode == 0, r.stderr
    page = (tmp_path / "report" / "index.html").read_text()
    assert page.count("<tr class=") == len(read_inloc_layout(tiny_building).queries)
    n_posed = sum(r.pose is not None for r in read_log(out.with_suffix(".log.jsonl")))
    assert n_posed > 0 and "cannot draw" not in page
    for col in ("query", "matches", "synth", "error"):  # every panel of every posed query is drawn
        assert page.count(f"_{col}.png") >= n_posed, col
        assert len(list((tmp_path / "report" / "img").glob(f"*_{col}.png"))) >= n_posed
    assert (tmp_path / "report" / "img" / "recall.png").is_file()


def test_cli_build_bad_source(tmp_path):
    r = _cli("build", str(tmp_path), "--out", str(tmp_path / "db"))
    assert r.returncode == 2 and "not a dataset" in r.stderr


@pytest.mark.slow
def test_store_fine_xyz_and_shortlist_match_the_slow_paths(tiny_building, tiny_db, tiny_results):
    from inloc.pose import lift_points

    loc = Localizer(tiny_db)
    for i in (0, len(loc.db) - 1):  # stored points = XYZ map at the fine cells
        g = loc.store.read_grids(i)
        X, ok = lift_points(g.fine_xy, loc.db[i].load_xyz())
        Xs = loc.store.read_fine_xyz(i)
        assert np.array_equal(np.isfinite(Xs).all(1), ok) and np.allclose(Xs[ok], X[ok])
    ds = read_inloc_layout(tiny_building)
    q = ds.queries[0]
    r = tiny_results[0]
    assert [(n, pytest.approx(s, abs=1e-5)) for _, n, s in loc.shortlist(q)] == r.shortlist
    # without the stored points (an older store) PnP reads the XYZ maps: the same poses
    loc._fine_points = lambda i, m: None
    slow = loc.localize(Query(q.name, q.image_path, q.camera))
    assert slow.status == r.status and slow.db_name == r.db_name
    assert [c.n_inliers for c in slow.candidates] == [c.n_inliers for c in r.candidates]


def test_store_keeps_shuffled_scan_points_for_densepv(tiny_building, tiny_db):
    from inloc.verify.points import shuffled

    loc = Localizer(tiny_db)
    scan = loc.db[0].scan
    xyz, rgb = loc.store.read_points(scan)
    assert isinstance(xyz, np.memmap) and xyz.dtype == np.float32 and rgb.dtype == np.uint8
    ref = shuffled(*loc.dataset.scans[scan].load(), cap=loc.config.pv.max_points)
    assert np.array_equal(xyz, ref[0]) and np.array_equal(rgb, ref[1])
    pts = loc.points_for(loc.db[0], loc.db[0].pose)  # the localizer renders the stored points
    assert len(pts[0]) > 0 and isinstance(loc._points.cache.get(scan)[0], np.memmap)
    # ... and the culling cells the build computed from them
    from inloc.verify.points import bin_points

    cells = loc.store.read_cells(scan)
    assert cells is not None and np.array_equal(cells["order"], bin_points(xyz, loc.config.pv.cull_grid).order)


def test_coarse_grid_cache_is_bounded_and_exact(tiny_db):
    loc = Localizer(tiny_db)
    a = loc._coarse_cells(0)
    assert loc._coarse_cells(0) is a  # served from memory
    ref = loc.store.read_grids(0, coarse_only=True)
    assert np.array_equal(a.desc, ref.coarse[ref.coarse_valid]) and np.array_equal(
        a.idx, np.flatnonzero(ref.coarse_valid)
    )
    two = loc.with_threads(2)  # shares the cache, its byte count included
    assert two.config.num_threads == 2 and two._coarse is loc._coarse and two.store is loc.store
    for c in (loc.config, two.config):
        c.matching.coarse_cache_mb = 2 * a.nbytes() / 2**20  # room for two images
    for i in range(5):
        loc._coarse_cells(i)
    assert len(loc._coarse.cells) == 2 and list(loc._coarse.cells) == [3, 4]
    assert loc._coarse.nbytes == sum(g.nbytes() for g in loc._coarse.cells.values())
    two._coarse_cells(1)
    assert list(loc._coarse.cells) == [4, 1] and loc._coarse.nbytes == sum(
        g.nbytes() for g in loc._coarse.cells.values()
    )


def _same_answers(a: LocalizationResult, b: LocalizationResult) -> bool:
    return (
        (a.query, a.status, a.db_name, a.reason) == (b.query, b.status, b.db_name, b.reason)
        and [c.n_inliers for c in a.candidates] == [c.n_inliers for c in b.candidates]
        and (a.pose is None) == (b.pose is None)
        and (a.pose is None or np.allclose(a.pose.t, b.pose.t, atol=1e-6))
    )


@pytest.mark.slow
def test_batch_on_worker_processes_gives_the_single_process_results(tiny_building, tiny_db, tiny_results, tmp_path):
    ds = read_inloc_layout(tiny_building)
    queries = [Query(q.name, q.image_path, q.camera) for q in ds.queries]
    loc = Localizer(tiny_db)
    log = tmp_path / "r.log.jsonl"
    first = loc.localize_batch(queries[:2], tmp_path / "r.txt", progress=False, workers=2)
    res = loc.localize_batch(queries, tmp_path / "r.txt", progress=False, workers=2)  # resumes after 2
    assert [r.query for r in res] == [q.name for q in queries]  # query order
    assert all(_same_answers(a, b) for a, b in zip(res, tiny_results))
    # bit for bit, whichever stream ran a query (pinned library threads; quaternions kept through JSON)
    exact = lambda r: {k: v for k, v in r.to_json().items() if k not in ("timings", "query_sha256")}  # noqa: E731
    assert [exact(a) for a in res] == [exact(b) for b in tiny_results]
    assert all(_same_answers(a, b) for a, b in zip(first, res[:2]))
    assert len(read_log(log)) == len(queries)  # each query once


@pytest.mark.slow
def test_build_on_worker_processes_writes_the_same_shards(tiny_building, tiny_db, tmp_path):
    import shutil

    out = tmp_path / "db"
    out.mkdir()
    shutil.copy(tiny_db / "describer.h5", out / "describer.h5")  # the same DenseVLAD vocabulary
    build_database(tiny_building, "default", out, progress=False, max_shards=2, workers=2)
    for i in range(2):
        with (
            h5py.File(out / "features" / f"shard_{i:05d}.h5") as a,
            h5py.File(tiny_db / "features" / f"shard_{i:05d}.h5") as b,
        ):
            assert sorted(a) == sorted(b)
            for k in a:
                assert a[k].attrs["name"] == b[k].attrs["name"]
                assert np.array_equal(a[k]["global_raw"][()], b[k]["global_raw"][()])
                for n in ("coarse", "fine", "fine_valid"):
                    assert np.array_equal(a[k]["grids"][n][()], b[k]["grids"][n][()])
                assert np.array_equal(a[k]["fine_xyz"][()], b[k]["fine_xyz"][()], equal_nan=True)


@pytest.mark.slow
def test_speed_options_keep_the_tiny_answers(tiny_building, tiny_db, tiny_results):
    """Progressive re-ranking, capped RANSAC and DensePV de-duplication change costs, not the
    answers on the tiny building (each is a config value; off = the paper's behaviour)."""
    ds = read_inloc_layout(tiny_building)
    ref = ds.reference_poses()
    cfg = get_config("default").replace(
        **{
            "homography.rerank_first": 5,
            "homography.max_tentatives": 64,
            "pv.dedup_position_m": 0.05,
            "pv.dedup_rotation_deg": 2.0,
        }
    )
    loc = Localizer(tiny_db, cfg)
    res = [loc.localize(Query(q.name, q.image_path, q.camera)) for q in ds.queries]
    assert [r.status for r in res] == [r.status for r in tiny_results]
    from inloc.geometry import pose_error

    for new, old in zip(res, tiny_results):
        if old.pose is not None and pose_error(ref[old.query], old.pose)[0] < 0.25:  # right answers stay right
            assert pose_error(ref[new.query], new.pose)[0] < 0.25
    assert any(r.evidence["n_verified"] < len(r.shortlist) for r in res)  # the options did skip work


@pytest.mark.slow
def test_head_stage_skips_densepv_when_it_cannot_stop(tiny_building, tiny_db):
    """A head stage whose poses hold no group of ``early_min_agreeing`` agreeing candidates skips its DensePV:
    with a group size no 3-candidate head can reach, DensePV runs once per query, on the final stage only."""
    ds = read_inloc_layout(tiny_building)
    qs = [Query(q.name, q.image_path, q.camera) for q in ds.queries]
    loc = Localizer(
        tiny_db,
        get_config("default").replace(
            **{"homography.rerank_first": 5, "homography.early_top": 3, "homography.early_min_agreeing": 4}
        ),
    )
    scored = []
    orig = loc._densepv
    loc._densepv = lambda st, order: (scored.append(len(order)), orig(st, order))[1]
    res = [loc.localize(q) for q in qs]
    assert all(r.status != "failed" for r in res)
    assert len(scored) == len(qs)  # never in a head stage
    assert all(n > 3 for n in scored)  # the final stage's candidates, not the head's 3


@pytest.mark.slow
def test_pnp_on_homography_inliers(tiny_building, tiny_db, tiny_results):
    """pnp.input = "homography_inliers" (paper): every PnP inlier of the answer is an inlier of a fresh
    homography verification of the candidate's fine matches, and the tiny queries still localize."""
    from inloc.build import describe_image
    from inloc.matching import match_coarse_to_fine
    from inloc.matching.homography import inlier_matches

    cfg = get_config("default").replace(**{"pnp.input": "homography_inliers"})
    loc = Localizer(tiny_db, cfg)
    ds = read_inloc_layout(tiny_building)
    res = [loc.localize(Query(q.name, q.image_path, q.camera)) for q in ds.queries]
    assert _recall({r.query: r.pose for r in res if r.localized}, ds) >= 0.5
    r, q = next((r, q) for r, q in zip(res, ds.queries) if r.localized)
    i = loc.names.index(r.db_name)
    qg, _ = describe_image(q.load_image(), loc.config, loc.describer, None, raw=False)
    fine = match_coarse_to_fine(qg, loc.store.read_grids(i), loc.config.matching)
    kept = inlier_matches(
        fine,
        qg.image_size,
        (loc.db[i].camera.width, loc.db[i].camera.height),
        loc.store.fine_cells(i),
        loc.config.homography,
    )
    assert 0 < len(kept) < len(fine)
    kept_pairs = {(tuple(a), tuple(b)) for a, b in zip(np.round(kept.q_xy, 2), np.round(kept.db_xy, 2))}
    got = {(tuple(a), tuple(b)) for a, b in zip(np.round(r.inlier_q_xy, 2), np.round(r.inlier_db_xy, 2))}
    assert got and got <= kept_pairs
    # an unknown value is refused by the config itself, naming the key and the choices
    with pytest.raises(InLocError, match="pnp.input.*tentatives"):
        loc.config.replace(**{"pnp.input": "everything"})


def test_describe_image_threads_bit_identical(tiny_building, tiny_db):
    """The query's dense SIFT on 2 threads (``SiftMemo.prefetch``, the word assignment in row blocks) gives
    the same grids and global descriptor, bit for bit, as one thread."""
    from inloc.build import describe_image

    loc = Localizer(tiny_db, get_config("default"))
    q = read_inloc_layout(tiny_building).queries[0]
    rgb = q.load_image()
    one = describe_image(rgb, loc.config, loc.describer, None, raw=False, threads=1)
    two = describe_image(rgb, loc.config, loc.describer, None, raw=False, threads=2)
    for name in ("coarse", "coarse_xy", "coarse_valid", "fine", "fine_xy", "fine_valid"):
        assert np.array_equal(getattr(one[0], name), getattr(two[0], name)), name
    assert np.array_equal(one[1], two[1])
    desc = loc.describer.local_descriptors(rgb)
    assert np.array_equal(desc, loc.describer.local_descriptors(rgb, threads=2))  # scales copied on 2 threads
    assert len(desc) > 2 * 4096  # several of faiss' query blocks: the split path is taken
    assert np.array_equal(loc.describer.vlad(desc, threads=1), loc.describer.vlad(desc, threads=2))
