"""Baselines (issue 8): SparsePE, Direct 2D-3D, BoW retrieval, and the ablation command.

The localization tests use the pitch-0 cutouts of the ``tiny`` synthetic building (72 of 216 images: the
queries are near-level, and the smaller database keeps the file well under a minute on a shared CPU).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from inloc.baselines.bow import BoWRetriever
from inloc.baselines.direct_2d3d import Direct2D3D
from inloc.baselines.sparse_pe import (
    SparseFeatures,
    extract_database_features,
    extract_sparse,
    features_signature,
    load_features,
    match_descriptors,
    rootsift,
    save_features,
    sparse_pe,
    spatial_verify,
)
from inloc.config import get_config
from inloc.datasets.inloc_layout import read_inloc_layout
from inloc.errors import InLocError
from inloc.geometry import pose_error


def _cfg():
    # a small vocabulary: the tiny database has ~10k descriptors
    return get_config("default").replace(
        **{"baselines.bow_vocab_size": 256, "baselines.bow_train_descriptors": 20_000, "baselines.bow_kmeans_iters": 10}
    )


@pytest.fixture(scope="module")
def tiny(tiny_building, tmp_path_factory):
    ds = read_inloc_layout(tiny_building)
    db = [d for d in ds.database if Path(d.name).stem.endswith("_0")]
    assert len(db) >= 36 and ds.queries
    cfg = _cfg()
    cache = tmp_path_factory.mktemp("baselines") / "sparse.h5"
    # every database image once (the ablation test reuses this cache); the pitch-0 subset below
    feats = extract_database_features(ds.database, cfg, cache)
    feats = {d.name: feats[d.name] for d in db}
    bow = BoWRetriever(cfg).fit([feats[d.name].desc for d in db])
    qfeats = [extract_sparse(q.load_image(), cfg.baselines) for q in ds.queries]
    return dict(ds=ds, db=db, cfg=cfg, cache=cache, feats=feats, bow=bow, qfeats=qfeats)


def _n_good(poses, queries, max_m=0.3, max_deg=5.0) -> int:
    errs = [pose_error(q.pose, p) if p is not None else (np.inf, np.inf) for p, q in zip(poses, queries)]
    return sum(e[0] <= max_m and e[1] <= max_deg for e in errs)


# ------------------------------------------------------------------------------------ features / cache
def test_rootsift_is_sqrt_of_l1_normalised():
    rng = np.random.default_rng(0)
    d = rng.uniform(0, 255, (5, 128)).astype(np.float32)
    r = rootsift(d)
    np.testing.assert_allclose(r**2, d / d.sum(1, keepdims=True), rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, rtol=1e-5)


def test_features_cache_roundtrip_and_errors(tiny, tmp_path):
    feats = {n: tiny["feats"][n] for n in list(tiny["feats"])[:3]}
    assert all(f.X is not None and len(f) > 0 for f in feats.values())
    p = tmp_path / "f.h5"
    save_features(p, feats, "sig1")
    back = load_features(p, "sig1")
    assert list(back) == list(feats)
    for n, f in feats.items():
        assert np.array_equal(back[n].xy, f.xy) and back[n].size == f.size
        assert np.array_equal(back[n].X, f.X, equal_nan=True)
        assert np.array_equal(back[n].desc, f.desc.astype(np.float16).astype(np.float32))
    with pytest.raises(InLocError, match="other parameters"):
        load_features(p, "sig2")
    with pytest.raises(InLocError, match="not found"):
        load_features(tmp_path / "missing.h5")
    (tmp_path / "bad.h5").write_bytes(b"not hdf5")
    with pytest.raises(InLocError, match="corrupt"):
        load_features(tmp_path / "bad.h5")


def test_database_features_come_from_cache(tiny):
    # the same images with their files gone: a complete cache must not touch them
    gone = [dataclasses.replace(d, image_path=Path("/nonexistent.jpg")) for d in tiny["db"]]
    again = extract_database_features(gone, tiny["cfg"], tiny["cache"])
    for d in tiny["db"]:
        assert np.array_equal(again[d.name].xy, tiny["feats"][d.name].xy)
    # other SIFT parameters: the cache is stale, so the (missing) images are read again
    other = tiny["cfg"].replace(**{"baselines.sift_contrast": 0.03})
    assert features_signature(other) != features_signature(tiny["cfg"])
    with pytest.raises(InLocError, match="not found"):
        extract_database_features(gone[:1], other, tiny["cache"])


def test_database_keypoints_have_world_points(tiny):
    d = tiny["db"][0]
    f = tiny["feats"][d.name]
    ok = np.isfinite(f.X).all(1)
    assert ok.mean() > 0.5
    # the cached 3D projects back onto the keypoints through the database pose
    uv, z = d.camera.project(d.pose.transform(f.X[ok]))
    assert np.all(z > 0) and np.median(np.linalg.norm(uv - f.xy[ok], axis=1)) < 0.75


# ------------------------------------------------------------------------------------ matching / verify
def test_match_descriptors_mutual_and_ratio():
    rng = np.random.default_rng(1)
    db = rootsift(rng.uniform(0, 1, (300, 128)))
    perm = rng.permutation(300)[:80]
    q = rootsift(db[perm] ** 2 + rng.normal(0, 1e-3, (80, 128)).clip(0))
    cfg = get_config().baselines
    m = match_descriptors(q, db, cfg)
    assert len(m) == 80 and np.array_equal(db[m[:, 1]], db[perm[m[:, 0]]])
    # an exact duplicate in the database: mutual NN keeps one, the ratio test rejects the ambiguous match
    db2 = np.concatenate([db, db[perm[:1]]])
    r = dataclasses.replace(cfg, match_ratio=0.8, match_mutual=False)
    m2 = match_descriptors(q, db2, r)
    assert 0 not in m2[:, 0] and len(m2) == 79
    assert len(match_descriptors(q[:0], db, cfg)) == 0


@pytest.mark.parametrize("model", ["fundamental", "homography"])
def test_spatial_verify_separates_inliers(model):
    rng = np.random.default_rng(2)
    H = np.array([[0.9, 0.05, 20], [-0.04, 1.1, 5], [1e-4, 0, 1]])
    src = rng.uniform(0, 600, (150, 2))
    dst_h = np.c_[src, np.ones(150)] @ H.T
    dst = dst_h[:, :2] / dst_h[:, 2:]
    out = rng.permutation(150)[:50]
    dst[out] = rng.uniform(0, 600, (50, 2))
    cfg = dataclasses.replace(get_config().baselines, verify_model=model)
    v = spatial_verify(src, dst, (640, 480), (640, 480), cfg)
    truth = np.ones(150, bool)
    truth[out] = False
    assert v.n_inliers >= 95 and v.inlier_mask[truth].mean() > 0.95
    if model == "homography":  # a fundamental matrix admits some outliers near their epipolar lines
        assert v.inlier_mask[~truth].mean() < 0.1
    assert spatial_verify(src[:5], dst[:5], (640, 480), (640, 480), cfg).n_inliers == 0
    with pytest.raises(InLocError, match="verify_model"):
        spatial_verify(src, dst, (640, 480), (640, 480), dataclasses.replace(cfg, verify_model="affine"))


# ------------------------------------------------------------------------------------ localization
def test_bow_retrieves_itself_and_the_query_floor(tiny):
    bow, db, feats = tiny["bow"], tiny["db"], tiny["feats"]
    textured = [i for i, d in enumerate(db) if len(feats[d.name]) >= 30]  # blank walls have no SIFT at all
    assert len(textured) > len(db) // 2
    for i in textured[::5]:
        idx, sc = bow.search(feats[db[i].name].desc, 3)
        assert idx[0] == i and sc[0] > sc[1]
    queries = tiny["ds"].queries
    hits = 0
    for q, qf in zip(queries, tiny["qfeats"]):
        idx, _ = bow.search(qf.desc, 5)
        hits += any(db[j].floor == q.floor and np.linalg.norm(db[j].pose.center - q.pose.center) < 2.5 for j in idx)
    assert hits >= len(queries) // 2


def test_bow_save_load_roundtrip(tiny, tmp_path):
    bow, qf = tiny["bow"], tiny["qfeats"][0]
    bow.save(tmp_path / "bow.npz")
    back = BoWRetriever.load(tmp_path / "bow.npz", tiny["cfg"])
    assert np.array_equal(back.scores(qf.desc), bow.scores(qf.desc))
    with pytest.raises(InLocError, match="bow_he_threshold"):
        BoWRetriever.load(tmp_path / "bow.npz", tiny["cfg"].replace(**{"baselines.bow_he_threshold": 20}))


def test_sparse_pe_localizes_tiny_queries(tiny):
    db, cfg = tiny["db"], tiny["cfg"]
    poses = []
    for q, qf in zip(tiny["ds"].queries, tiny["qfeats"]):
        idx, sc = tiny["bow"].search(qf.desc, 10)
        r = sparse_pe(qf, q.camera, idx, db, tiny["feats"], cfg, sc)
        assert [c.n_verified for c in r.candidates] == sorted((c.n_verified for c in r.candidates), reverse=True)
        assert (r.pose is None) == (r.best is None) and (r.reason == "") == (r.best is not None)
        poses.append(r.pose)
    assert _n_good(poses, tiny["ds"].queries) >= 3


def test_direct_2d3d_localizes_tiny_queries(tiny):
    d23 = Direct2D3D(tiny["cfg"]).fit(tiny["db"], tiny["feats"])
    assert len(d23) > 1000
    poses = []
    for q, qf in zip(tiny["ds"].queries, tiny["qfeats"]):
        r = d23.localize(qf, q.camera)
        assert len(r.images) <= tiny["cfg"].baselines.direct_top_images
        assert all(tiny["db"][i].floor == r.floor for i in r.images)
        poses.append(r.pose)
    assert _n_good(poses, tiny["ds"].queries) >= 3


def test_baseline_errors(tiny):
    cfg = tiny["cfg"]
    with pytest.raises(InLocError, match="before fit"):
        BoWRetriever(cfg).search(np.zeros((3, 128), np.float32), 5)
    with pytest.raises(InLocError, match="no database images"):
        BoWRetriever(cfg).fit([])
    with pytest.raises(InLocError, match="bow_he_bits"):
        BoWRetriever(cfg.replace(**{"baselines.bow_he_bits": 60})).fit([np.ones((40, 128), np.float32)])
    with pytest.raises(InLocError, match="before fit"):
        Direct2D3D(cfg).localize(tiny["qfeats"][0], tiny["ds"].queries[0].camera)
    d = tiny["db"][0]
    f = tiny["feats"][d.name]
    no3d = {d.name: SparseFeatures(f.xy, f.desc, f.size, np.full_like(f.X, np.nan))}
    with pytest.raises(InLocError, match="3D point"):
        Direct2D3D(cfg).fit([d], no3d)
    empty = SparseFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), (320, 240))
    r = Direct2D3D(cfg).fit(tiny["db"][:4], tiny["feats"]).localize(empty, tiny["ds"].queries[0].camera)
    assert r.pose is None and r.reason


# ------------------------------------------------------------------------------------ ablation
def test_ablation_command_writes_every_row(tiny, tiny_building, tiny_db, tmp_path):
    import shutil

    from inloc.baselines.ablation import ROWS, row_label
    from inloc.cli import main

    db, out = tmp_path / "db", tmp_path / "ablation"
    shutil.copytree(tiny_db, db)  # the ablation caches its sparse features inside the database folder
    cache = db / "baselines" / "sparse_features.h5"
    cache.parent.mkdir()
    shutil.copy(tiny["cache"], cache)  # computed once by the fixture: the ablation must reuse it as is
    stamp = cache.stat().st_mtime_ns
    small = [
        "--set",
        "baselines.bow_vocab_size=128",
        "--set",
        "baselines.bow_train_descriptors=10000",
        "--set",
        "retrieval.top_k=5",
        "--set",
        "homography.rerank_top=3",
        "--set",
        "baselines.pose_top=3",
    ]
    assert main(["ablation", str(db), "--queries", str(tiny_building), "--out", str(out), "--limit", "1", *small]) == 0
    assert cache.stat().st_mtime_ns == stamp
    table = (out / "table.md").read_text()
    cfg = get_config()
    for r in ROWS:
        assert f"| {row_label(r, cfg)} | 1 |" in table
        assert (out / "results" / f"{r}.txt").is_file()
    lines = (out / "table.csv").read_text().splitlines()
    assert [ln.split(",")[0] for ln in lines[1:]] == list(ROWS)
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list((db / "baselines").glob("bow_*.npz"))  # the BoW vocabulary is cached too
