"""Retrieval: faiss index, DenseVLAD, co-visibility ground truth and recall@N."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from inloc.cli import main as cli_main
from inloc.config import DenseVLADConfig, RetrievalGTConfig, get_config
from inloc.datasets.model import ArrayXYZ, DatabaseImage, Dataset, Query
from inloc.errors import InLocError
from inloc.geometry import Camera, look_at
from inloc.retrieval import DenseVLAD, GlobalIndex, load_global_describer, make_global_describer, pack_signs
from inloc.retrieval.evaluate import (
    CovisibilityGT,
    describe_database,
    random_recall,
    retrieval_recall,
    shortlist_dataset,
)

FAST = DenseVLADConfig(bin_sizes=(4, 6), step=3, max_side=160, vocab_size=16, train_descriptors=20_000)


# ------------------------------------------------------------------------------------------ index
def _brute(db, q, k):
    dbn = db / np.linalg.norm(db, axis=1, keepdims=True)
    s = (q / np.linalg.norm(q, axis=1, keepdims=True)) @ dbn.T
    return np.argsort(-s, axis=1, kind="stable")[:, :k], np.sort(s, axis=1)[:, ::-1][:, :k]


def test_index_exact_and_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    db, q = rng.normal(size=(500, 32)), rng.normal(size=(7, 32))
    idx = GlobalIndex(32)
    idx.add(db[:200])
    idx.add(db[200:])  # ids continue across add() calls
    I, S = idx.search(q, 10)
    bI, bS = _brute(db, q, 10)
    np.testing.assert_array_equal(I, bI)
    np.testing.assert_allclose(S, bS, atol=1e-5)
    i1, s1 = idx.search(q[0], 10)  # single query -> 1-D
    assert i1.shape == (10,) and np.array_equal(i1, I[0])
    idx.save(tmp_path / "g.h5")
    re = GlobalIndex.load(tmp_path / "g.h5")
    I2, S2 = re.search(q, 10)
    np.testing.assert_array_equal(I2, I)
    np.testing.assert_array_equal(S2, S)


def test_index_floor_restriction():
    rng = np.random.default_rng(1)
    db, q = rng.normal(size=(300, 16)), rng.normal(size=(4, 16))
    floors = np.array(["A", "B", "C"])[rng.integers(0, 3, 300)]
    idx = GlobalIndex(16)
    idx.add(db)
    allowed = floors == "B"
    I, S = idx.search(q, 20, allowed)
    assert np.all(allowed[I])
    sub = np.flatnonzero(allowed)
    bI, _ = _brute(db[sub], q, 20)
    np.testing.assert_array_equal(I, sub[bI])
    few = np.zeros(300, bool)
    few[[3, 50, 99]] = True
    I3, _ = idx.search(q[0], 20, few)  # fewer allowed than k -> only those
    assert sorted(I3.tolist()) == [3, 50, 99]
    with pytest.raises(InLocError, match="allowed"):
        idx.search(q, 5, np.ones(10, bool))


def test_binary_index_hamming(tmp_path):
    rng = np.random.default_rng(2)
    db, q = rng.normal(size=(400, 64)), rng.normal(size=(3, 64))
    idx = GlobalIndex(64, binary=True)
    idx.add(pack_signs(db))
    I, S = idx.search(pack_signs(q), 5)
    ham = ((q[:, None] > 0) != (db[None] > 0)).sum(-1)
    np.testing.assert_allclose(S, 1 - 2 * np.sort(ham, axis=1)[:, :5] / 64)
    assert np.all(ham[np.arange(3)[:, None], I] == np.sort(ham, axis=1)[:, :5])
    idx.save(tmp_path / "b.h5")
    I2, S2 = GlobalIndex.load(tmp_path / "b.h5").search(pack_signs(q), 5)
    assert np.array_equal(I2, I) and np.array_equal(S2, S)
    with pytest.raises(InLocError, match="uint8"):
        idx.search(q, 5)
    with pytest.raises(InLocError, match="NaN"):
        GlobalIndex(4).add(np.full((1, 4), np.nan))


# ------------------------------------------------------------------------------------------ DenseVLAD
def _texture(rng, h=180, w=240):
    """A random 'place': blurred noise, rectangles and lines at several scales (deterministic)."""
    img = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 3)
    for _ in range(25):
        x, y = rng.integers(0, w - 20), rng.integers(0, h - 20)
        c = rng.uniform(0, 255, 3).tolist()
        if rng.random() < 0.5:
            x2, y2 = int(x + rng.integers(5, 60)), int(y + rng.integers(5, 60))
            cv2.rectangle(img, (int(x), int(y)), (x2, y2), c, -1)
        else:
            cv2.line(img, (int(x), int(y)), (int(rng.integers(0, w)), int(rng.integers(0, h))), c, 2)
    return img


def _view(place, rng):
    """A different view of a place: crop, zoom, brightness/contrast change, noise."""
    h, w = place.shape[:2]
    s = rng.uniform(0.75, 0.9)
    ch, cw = int(h * s), int(w * s)
    y, x = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
    v = cv2.resize(place[y : y + ch, x : x + cw], (160, 120), interpolation=cv2.INTER_AREA)
    v = v * rng.uniform(0.7, 1.3) + rng.uniform(-20, 20) + rng.normal(0, 4, v.shape)
    return v.clip(0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def places():
    rng = np.random.default_rng(0)
    P = [_texture(rng) for _ in range(12)]
    db = [_view(p, rng) for p in P for _ in range(3)]
    labels = np.repeat(np.arange(12), 3)
    queries = [_view(p, rng) for p in P]
    return db, labels, queries


def test_densevlad_recognises_places_and_round_trips(places, tmp_path):
    db, labels, queries = places
    dv = DenseVLAD(FAST)
    D = dv.fit_describe(db)
    assert D.shape == (36, min(FAST.pca_dim, 35))  # whitening capped at n_database - 1
    np.testing.assert_allclose(np.linalg.norm(D, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(D[4], dv.describe(db[4]), atol=1e-5)
    idx = GlobalIndex(D.shape[1])
    idx.add(D)
    I, _ = idx.search(np.stack([dv.describe(q) for q in queries]), 1)
    top1 = float(np.mean(labels[I[:, 0]] == np.arange(12)))
    # 12 places x 3 views: a random top-1 is right with p = 3/36 = 0.08; a working VLAD gets most
    assert top1 >= 0.75, top1
    dv.save(tmp_path / "dv.h5")
    re = DenseVLAD.load(tmp_path / "dv.h5")
    assert re.cfg == FAST
    np.testing.assert_array_equal(re.describe(queries[0]), dv.describe(queries[0]))
    # the raw (pre-PCA) descriptor: intra-normalised per word then power + L2 normalised
    raw = dv.describe_raw(queries[0])
    assert raw.shape == (16 * 128,) and np.linalg.norm(raw) == pytest.approx(1, abs=1e-5)


def test_densevlad_fit_iterator_equals_list(places):
    db = places[0][:10]
    cfg = DenseVLADConfig(**{**FAST.__dict__, "whiten": False})
    a = DenseVLAD(cfg).fit(db)
    b = DenseVLAD(cfg).fit(iter(db))  # one-shot iterator: materialised, same result
    np.testing.assert_allclose(a.centers, b.centers, atol=1e-5)
    assert a.dim == 16 * 128
    np.testing.assert_allclose(a.describe(db[0]), b.describe(db[0]), atol=1e-5)


def test_densevlad_local_descriptors_are_the_kept_cells_of_every_scale():
    """The (N, 128) local descriptors: each scale's cells with contrast >= the threshold, in grid order, scales
    in ``bin_sizes`` order (written in place item by item: the same rows as a boolean row index)."""
    from inloc.features.dense_sift import SiftMemo

    rng = np.random.default_rng(1)
    rgb = cv2.GaussianBlur(rng.integers(0, 256, (90, 120, 3), dtype=np.uint8), (0, 0), 1.2)
    rgb[:, :40] = 128  # flat: its cells are dropped
    cfg = DenseVLADConfig(bin_sizes=(4, 6), contrast_threshold=0.005)
    vlad, memo = DenseVLAD(cfg), SiftMemo()
    got = vlad.local_descriptors(rgb, memo)
    scales = [memo.rootsift(*req) for req in vlad.sift_requests(rgb)]
    want = [d.desc.reshape(-1, 128)[d.norm.ravel() >= cfg.contrast_threshold] for d in scales]
    assert 0 < len(got) < sum(d.norm.size for d in scales)  # some cells kept, some dropped
    assert got.dtype == np.float32 and got.flags.c_contiguous and np.array_equal(got, np.concatenate(want))


def test_densevlad_errors(tmp_path):
    with pytest.raises(InLocError, match="fit"):
        DenseVLAD(FAST).describe(np.zeros((50, 50, 3), np.uint8))
    with pytest.raises(InLocError, match="not found"):
        DenseVLAD.load(tmp_path / "none.h5")
    GlobalIndex(8).save(tmp_path / "idx.h5")
    with pytest.raises(InLocError, match="not a DenseVLAD"):
        DenseVLAD.load(tmp_path / "idx.h5")
    with pytest.raises(InLocError, match="image"):
        DenseVLAD(FAST).local_descriptors(np.zeros(10))


def test_make_global_describer(tmp_path, places):
    cfg = get_config().replace(**{"retrieval.densevlad.vocab_size": 16, "retrieval.densevlad.max_side": 120})
    d = make_global_describer(cfg)
    assert isinstance(d, DenseVLAD) and not d.fitted
    d.fit(places[0][:8])
    d.save(tmp_path / "d.h5")
    np.testing.assert_array_equal(
        load_global_describer(cfg, tmp_path / "d.h5").describe(places[2][0]), d.describe(places[2][0])
    )
    with pytest.raises(InLocError, match="retrieval.method: 'bow' is not allowed"):
        make_global_describer(get_config().replace(**{"retrieval.method": "bow"}))


# ------------------------------------------------------------------------------------------ ground truth
CAM = Camera(100.0, 100.0, 49.5, 39.5, 100, 80)


def _wall_view(center, target, xyz_ok=True):
    """A camera looking at the wall z = 5 (x, y in [-10, 10]); XYZ by ray-plane intersection."""
    pose = look_at(np.array(center, float), np.array(target, float), up=(0, -1, 0))
    uv = CAM.pixel_grid().reshape(-1, 2)
    rays = CAM.bearings(uv) @ pose.R  # world directions (R^T d)
    c = pose.center
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (5.0 - c[2]) / rays[:, 2]
    X = c + s[:, None] * rays
    X[~(s > 0) | (np.abs(X[:, 0]) > 10) | (np.abs(X[:, 1]) > 10)] = np.nan
    if not xyz_ok:
        X[:] = np.nan
    return pose, X.reshape(CAM.height, CAM.width, 3).astype(np.float32)


def _gt_dataset():
    specs = {  # name: (centre, target, has xyz, floor)
        "front": ((0, 0, 0), (0, 0, 5), True, "F1"),
        "shifted": ((1.0, 0, 0.3), (1.0, 0, 5), True, "F1"),
        "far_side": ((8, 0, 0), (8, 0, 5), True, "F1"),  # other part of the wall
        "oblique": ((-4.5, 0, 3.5), (0.5, 0, 5.2), True, "F1"),  # same surface, rays ~70 deg apart
        "away": ((0, 0, 0), (0, 0, -5), True, "F1"),  # looks away: no 3D on the wall
        "other_floor": ((0, 0, 0), (0, 0, 5), True, "F2"),
        "no_xyz_near": ((0.3, 0, 0), (0.3, 0, 5), False, "F1"),
        "no_xyz_far": ((6, 0, 0), (6, 0, 5), False, "F1"),
    }
    db = []
    for name, (c, t, ok, floor) in specs.items():
        pose, X = _wall_view(c, t, ok)
        db.append(DatabaseImage(name, None, CAM, pose, floor, None, ArrayXYZ(X)))  # type: ignore[arg-type]
    qpose, _ = _wall_view((0.2, 0, 0.1), (0.2, 0, 5))
    q = Query("q", None, CAM, qpose, "F1")  # type: ignore[arg-type]
    blind = look_at(np.array([0, 0, 0.0]), np.array([0, 5, 0.0]))  # looks along the wall
    q_nopos = Query("q_blind", None, CAM, blind, "F1")  # type: ignore[arg-type]
    return Dataset("wall", db, [q, q_nopos])


def test_covisibility_ground_truth():
    ds = _gt_dataset()
    gt = CovisibilityGT(ds, RetrievalGTConfig())
    pos = dict(zip([d.name for d in ds.database], gt.positives(ds.queries[0])))
    assert pos == {
        "front": True,
        "shifted": True,
        "far_side": False,
        "oblique": False,
        "away": False,
        "other_floor": False,
        "no_xyz_near": True,
        "no_xyz_far": False,
    }
    assert not gt.positives(ds.queries[1]).any()


def test_retrieval_recall_counts_ranks():
    ds = _gt_dataset()
    short = {"q": ["far_side", "away", "shifted", "front"], "q_blind": ["front"], "unknown_query": ["front"]}
    r = retrieval_recall(short, ds, Ns=(1, 2, 3, 10))
    assert r["first_positive_rank"] == {"q": 3}
    assert r["recall"] == {1: 0.0, 2: 0.0, 3: 1.0, 10: 1.0}
    assert r["n_queries"] == 1 and r["n_no_positive"] == 1
    assert r["recall_all"][3] == 0.5
    assert r["random"][1] == pytest.approx(3 / 8)
    with pytest.raises(InLocError, match="unknown database"):
        retrieval_recall({"q": ["nope"]}, ds)


def test_random_recall():
    assert random_recall(1, 10, 1) == pytest.approx(0.1)
    assert random_recall(2, 10, 2) == pytest.approx(1 - (8 / 10) * (7 / 9))
    assert random_recall(5, 10, 6) == 1.0 and random_recall(0, 10, 5) == 0.0


# ------------------------------------------------------------------------------------------ tiny building
def test_densevlad_on_tiny_building(tiny_building):
    """recall@10 on the synthetic building, far above a random shortlist.

    Ground truth: the lenient co-visibility rule (>= 10 % of a cutout's points visible, rays within
    60 deg, scale within 2x): the tiny building's 6 queries stand away from the 4 scans, so the strict
    default leaves half of them without any positive. Bound: recall@10 >= 0.5 (3 of 6) and >= random
    + 0.25, where random@10 (from the counts of positives) is ~0.3; plus the similarity of positives
    must rank above negatives (mean AUC >= 0.6, 0.5 = chance; measured 0.65-0.69), a statistic over ~50
    positive pairs.
    """
    from inloc.datasets.inloc_layout import read_inloc_layout

    ds = read_inloc_layout(tiny_building)
    cfg = get_config().replace(
        **{
            "retrieval.densevlad.max_side": 160,
            "retrieval.densevlad.bin_sizes": (3, 4, 6),
            "retrieval.densevlad.step": 3,
            "retrieval.densevlad.vocab_size": 32,
            "retrieval.densevlad.train_descriptors": 10_000,
        }
    )
    dv = make_global_describer(cfg)
    D = describe_database(ds, dv)
    short = shortlist_dataset(ds, cfg, describer=dv, database_descriptors=D)
    gt = CovisibilityGT(ds, RetrievalGTConfig(min_overlap=0.1, max_angle_deg=60, max_scale=2))
    r = retrieval_recall(short, ds, gt=gt)
    assert r["n_queries"] >= 5
    assert r["recall"][10] >= 0.5 and r["recall"][10] >= r["random"][10] + 0.25, r
    aucs = []
    for q in ds.queries:
        pos = gt.positives(q)
        if pos.any():
            s = D @ dv.describe(q.load_image())
            aucs.append(np.mean(s[pos][:, None] > s[~pos][None, :]))
    assert np.mean(aucs) >= 0.6, aucs


def test_cli_evaluate_retrieval_errors(tmp_path, capsys):
    assert cli_main(["evaluate-retrieval", str(tmp_path / "missing")]) == 2
    assert "not an InLoc layout" in capsys.readouterr().err
