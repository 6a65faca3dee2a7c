"""DensePE grids, binarization, coarse-to-fine matching and homography verification / re-ranking."""

from __future__ import annotations

import cv2
import h5py
import numpy as np
import pytest
import skimage.data

from inloc.config import get_config
from inloc.errors import InLocError
from inloc.features import binarize as bz
from inloc.features.grids import extract_grids, for_storage, grids_from_cnn_maps, read_grids, write_grids
from inloc.matching import match_coarse_to_fine, rerank, verify
from inloc.matching.coarse_to_fine import fine_windows

# a known homography: ~8 deg in-plane rotation, 10 % zoom, mild perspective
H_GT = np.array([[1.08, -0.15, 20.0], [0.13, 1.06, -30.0], [1e-4, -5e-5, 1.0]])


def _transfer(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return cv2.perspectiveTransform(xy[None].astype(np.float64), H)[0]


@pytest.fixture(scope="module")
def pair():
    img = cv2.resize(skimage.data.astronaut(), (640, 480), interpolation=cv2.INTER_AREA)
    warped = cv2.warpPerspective(img, H_GT, (640, 480), flags=cv2.INTER_LINEAR)
    return img, warped


G168 = {"coarse_bin": 16, "coarse_stride": 16, "fine_bin": 8, "fine_stride": 8}  # the fast grids


def _grids(img, binary=False, **dense):
    """Grids of ``img``: the 16/8 grids (the fractions below were measured on them) unless overridden."""
    cfg = get_config()
    cfg.dense.binarize = binary
    for k, v in {**G168, **dense}.items():
        setattr(cfg.dense, k, v)
    return extract_grids(img, cfg.dense)


# ------------------------------------------------------------------------------ grids
def test_grids_geometry_and_original_pixels():
    img = cv2.resize(skimage.data.astronaut(), (1280, 960))
    g = _grids(img)  # features at 640 px: cell centres in 1280 px units
    assert g.image_size == (1280, 960)
    xs, ys, sx, sy = g.axes("coarse")
    assert abs(sx - 32) < 1e-3 and abs(sy - 32) < 1e-3  # coarse stride 16 px at half resolution
    assert abs(xs[0] - ((24 + 0.5) * 2 - 0.5)) < 1e-3  # first centre 1.5 bins in, pixel-centre rule
    assert g.axes("fine")[2] == pytest.approx(16)
    assert g.coarse.dtype == np.float32 and np.allclose(np.linalg.norm(g.coarse[g.coarse_valid], axis=1), 1, atol=1e-4)
    flat = np.zeros((480, 640, 3), np.uint8)
    flat[:, 320:] = skimage.data.astronaut()[:480, :320]
    gf = _grids(flat)  # blank half = low contrast = invalid
    left = gf.coarse_xy[:, 0] < 280
    assert not gf.coarse_valid[left].any() and gf.coarse_valid[gf.coarse_xy[:, 0] > 360].mean() > 0.8
    with pytest.raises(InLocError):
        extract_grids(np.zeros((480, 640)), get_config().dense)
    assert extract_grids(img, get_config().dense).axes("fine")[2] == pytest.approx(8)  # default: stride 4
    with pytest.raises(InLocError):
        _grids(img, kind="vgg16")  # no network given
    with pytest.raises(InLocError):
        _grids(img, kind="surf")


def test_fine_windows_cover_3x3_coarse_cells():
    g = _grids(cv2.resize(skimage.data.astronaut(), (640, 480)))
    _, _, csx, csy = g.axes("coarse")
    ci = np.arange(len(g.coarse))
    W = fine_windows(g, ci, 1)
    assert W.shape == (len(ci), 36)  # 2:1 strides: 6 x 6 fine cells
    m, k = np.nonzero(W >= 0)
    d = np.abs(g.fine_xy[W[m, k]] - g.coarse_xy[ci[m]])
    assert (d[:, 0] <= 1.5 * csx).all() and (d[:, 1] <= 1.5 * csy).all()
    inner = (g.coarse_xy[:, 0] > 60) & (g.coarse_xy[:, 0] < 580) & (g.coarse_xy[:, 1] > 60) & (g.coarse_xy[:, 1] < 420)
    full = fine_windows(_grids(np.full((480, 640, 3), 128, np.uint8), min_contrast=-1.0), ci, 1) >= 0
    assert full[inner].all()  # away from borders all 36 cells exist


def test_grids_h5_roundtrip(tmp_path, pair):
    for binary in (False, True):
        g = _grids(pair[0], binary)
        with h5py.File(tmp_path / "g.h5", "a") as f:
            write_grids(f.require_group(f"img/{binary}"), g)
        with h5py.File(tmp_path / "g.h5", "r") as f:
            r = read_grids(f[f"img/{binary}"])
        for name in ("coarse", "coarse_xy", "coarse_valid", "fine", "fine_xy", "fine_valid"):
            a, b = getattr(g, name), getattr(r, name)
            assert a.dtype == b.dtype and np.array_equal(a, b), name
        assert (r.coarse_shape, r.fine_shape, r.image_size) == (g.coarse_shape, g.fine_shape, g.image_size)
        assert r.binary == binary
    with h5py.File(tmp_path / "g.h5", "a") as f:
        with pytest.raises(InLocError):
            read_grids(f.require_group("empty"))


def test_float16_storage_halves_disk_and_keeps_matches(tmp_path, pair):
    g, gb = _grids(pair[0]), _grids(pair[1])
    h = for_storage(g, "float16")
    assert h.fine.dtype == np.float16 and h.nbytes() < 0.6 * g.nbytes()
    with h5py.File(tmp_path / "g16.h5", "w") as f:
        write_grids(f.require_group("a"), h)
    with h5py.File(tmp_path / "g16.h5", "r") as f:
        r = read_grids(f["a"])
    assert r.fine.dtype == np.float32 and np.abs(r.fine - g.fine).max() < 1e-3  # read back as float32
    cfg = get_config().matching
    m32, m16 = match_coarse_to_fine(gb, g, cfg), match_coarse_to_fine(gb, r, cfg)
    pairs = lambda m: set(zip(m.q_idx.tolist(), m.db_idx.tolist()))  # noqa: E731
    assert len(m32) > 100 and len(pairs(m32) & pairs(m16)) > 0.99 * len(m32)  # (measured: 3429 of 3430)
    binary = _grids(pair[0], True)
    assert for_storage(binary, "float16") is binary
    with pytest.raises(InLocError, match="storage_dtype"):
        for_storage(g, "int8")


def test_grids_from_cnn_maps():
    import torch

    rng = np.random.default_rng(0)
    conv5 = rng.normal(size=(1, 512, 30, 40)).astype(np.float32)
    conv3 = np.maximum(rng.normal(size=(256, 60, 80)), 0).astype(np.float32)
    conv3[:, 0, 0] = 0  # a dead (all-zero) cell
    g = grids_from_cnn_maps(torch.from_numpy(conv3), conv5, (1600, 1200))
    assert g.coarse_shape == (30, 40) and g.fine_shape == (60, 80)
    assert np.allclose(g.coarse_xy[1], [(1.5 * 40) - 0.5, 0.5 * 40 - 0.5])  # 40 px cells
    assert not g.fine_valid[0] and g.fine_valid[1:].all()
    assert np.allclose(g.coarse[5], conv5[0, :, 0, 5] / np.linalg.norm(conv5[0, :, 0, 5]), atol=1e-6)
    assert fine_windows(g, np.array([40 * 10 + 10]), 1).shape == (1, 36)  # conv5 3x3 = 6x6 conv3

    class FakeCNN:
        def forward_all(self, rgb):
            assert rgb.shape == (480, 640, 3)  # resized to max_side before the network
            return {"conv3": conv3, "conv5": conv5, "global": None}

    cfg = get_config().dense
    cfg.kind = "vgg16"
    g2 = extract_grids(np.zeros((960, 1280, 3), np.uint8), cfg, cnn=FakeCNN())
    assert g2.image_size == (1280, 960) and np.allclose(g2.coarse_xy[1], [1.5 * 32 - 0.5, 15.5])


# ------------------------------------------------------------------------------ binarization
def test_binarize_and_hamming_mutual_nn():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(300, 128)).astype(np.float32)
    b = bz.binarize(d)
    assert b.shape == (300, 16) and b.dtype == np.uint8
    assert np.array_equal(np.unpackbits(b, axis=1).astype(bool), d > 0)
    bm = bz.binarize(np.abs(d), "mean")  # non-negative input: centred per row
    assert np.array_equal(np.unpackbits(bm, axis=1).astype(bool), np.abs(d) > np.abs(d).mean(1, keepdims=True))
    with pytest.raises(InLocError):
        bz.binarize(d, "median")
    q = bz.binarize(d[:200] + rng.normal(0, 0.3, (200, 128)).astype(np.float32))
    D = (np.unpackbits(q, axis=1)[:, None, :] != np.unpackbits(b, axis=1)[None]).sum(-1)
    assert np.array_equal(bz.hamming_distances(q, b), D)
    ia, ib, dist = bz.hamming_mutual_nn(q, b)
    mutual = [(i, j) for i, j in enumerate(D.argmin(1)) if D[:, j].argmin() == i]
    assert list(zip(ia.tolist(), ib.tolist())) == mutual and np.array_equal(dist, D[ia, ib])
    assert (ia == ib).mean() > 0.95  # noisy copies find their originals
    # the faiss path (large arrays) gives the same mutual pairs up to distance ties
    fa, fd, _ = bz._nn_faiss(q, b)
    assert np.array_equal(fd, D.min(1)) and np.array_equal(D[np.arange(200), fa], D.min(1))


# ------------------------------------------------------------------------------ coarse-to-fine
def test_default_grids_follow_known_homography(pair):
    cfg = get_config()
    g0, g1 = extract_grids(pair[0], cfg.dense), extract_grids(pair[1], cfg.dense)
    m = match_coarse_to_fine(g0, g1, cfg.matching)
    err = np.linalg.norm(_transfer(H_GT, m.q_xy) - m.db_xy, axis=1)
    assert len(m) > 5000 and (err < 12).mean() > 0.9 and np.median(err) < 2.5


@pytest.mark.parametrize("refine", ["none", "parabola"])
def test_coarse_to_fine_follows_known_homography(pair, refine):
    cfg = get_config().matching
    cfg.refine = refine
    g0, g1 = _grids(pair[0]), _grids(pair[1])
    m = match_coarse_to_fine(g0, g1, cfg)
    err = np.linalg.norm(_transfer(H_GT, m.q_xy) - m.db_xy, axis=1)
    assert len(m) > 1500 and len(m.coarse_pairs) > 300
    assert (err < 12).mean() > 0.9  # within ~1.5 fine cells of the truth
    # quantised to 8 px cells the median error is ~3 px; the parabola fit brings it near 1 px
    assert np.median(err) < (4.0 if refine == "none" else 2.0)
    pairs = m.q_idx * len(g1.fine) + m.db_idx
    assert len(np.unique(pairs)) == len(pairs)  # duplicates removed
    assert g0.fine_valid[m.q_idx].all() and g1.fine_valid[m.db_idx].all()


def test_binary_matching_keeps_most_float_matches(pair):
    cfg = get_config().matching
    cfg.refine = "none"
    mf = match_coarse_to_fine(_grids(pair[0]), _grids(pair[1]), cfg)
    gb0, gb1 = _grids(pair[0], True), _grids(pair[1], True)
    mb = match_coarse_to_fine(gb0, gb1, cfg)
    same = np.isin(mf.q_idx * 10**6 + mf.db_idx, mb.q_idx * 10**6 + mb.db_idx).mean()
    # measured here: 75 % of the float pairs are found identically by Hamming matching ...
    assert same > 0.7, same
    # ... and 89 % have a binary match of the same query cell within 1.5 fine cells
    best = np.full((len(gb0.fine), 2), np.inf)
    order = np.lexsort((mb.sim, mb.q_idx))  # per query cell, the best binary match last
    best[mb.q_idx[order]] = mb.db_xy[order]
    near = np.linalg.norm(best[mf.q_idx] - mf.db_xy, axis=1) <= 12
    assert near.mean() > 0.85, near.mean()
    ef = np.linalg.norm(_transfer(H_GT, mf.q_xy) - mf.db_xy, axis=1)
    eb = np.linalg.norm(_transfer(H_GT, mb.q_xy) - mb.db_xy, axis=1)
    assert (eb < 12).sum() > 0.9 * (ef < 12).sum()  # measured: 97 % as many correct matches
    gf = _grids(pair[0])
    ratio = (gf.coarse.nbytes + gf.fine.nbytes) / (gb0.coarse.nbytes + gb0.fine.nbytes)
    assert ratio == pytest.approx(32)  # descriptor memory: 32x


def test_incompatible_grids_rejected(pair):
    with pytest.raises(InLocError):
        match_coarse_to_fine(_grids(pair[0]), _grids(pair[1], True), get_config().matching)


def test_no_valid_cells_gives_no_matches(pair):
    blank = _grids(np.zeros((480, 640, 3), np.uint8))
    m = match_coarse_to_fine(blank, _grids(pair[1]), get_config().matching)
    assert len(m) == 0 and m.q_xy.shape == (0, 2)
    h = verify(m, (640, 480), (640, 480), len(blank.fine), get_config().homography)
    assert h.n_inliers == 0 and h.reason == "too few tentative matches"


# ------------------------------------------------------------------------------ verification, re-ranking
def test_homography_verification_separates_true_pair_from_confuser(pair):
    cfg = get_config().replace(**{"homography.max_tentatives": 0})  # RANSAC on every tentative (paper)
    g0, g1 = _grids(pair[0]), _grids(pair[1])
    confuser = _grids(cv2.resize(skimage.data.coffee(), (640, 480)))
    m_true = match_coarse_to_fine(g0, g1, cfg.matching)
    m_conf = match_coarse_to_fine(g0, confuser, cfg.matching)
    h_true = verify(m_true, g0.image_size, g1.image_size, len(g1.fine), cfg.homography)
    h_conf = verify(m_conf, g0.image_size, confuser.image_size, len(confuser.fine), cfg.homography)
    assert h_true.n_inliers > 0.8 * len(m_true) and len(h_true.homographies) >= 1
    H = h_true.homographies[0] / h_true.homographies[0][2, 2]
    inner = np.array([[100, 100], [540, 100], [540, 380], [100, 380]], float)  # inside the overlap
    assert np.abs(_transfer(H, inner) - _transfer(H_GT, inner)).max() < 3
    assert h_conf.n_inliers < 0.1 * h_true.n_inliers
    # the paper's rule: a first homography with too few inliers scores 0
    strict = verify(m_true, g0.image_size, g1.image_size, 10**6, cfg.homography)
    assert strict.n_inliers == 0 and not strict.inlier_mask.any() and "inliers" in strict.reason
    assert strict.raw_inliers and strict.raw_inliers[0] > 0.8 * len(m_true)
    off = verify(
        m_true,
        g0.image_size,
        g1.image_size,
        len(g1.fine),
        get_config().replace(**{"homography.enabled": False}).homography,
    )
    assert off.n_inliers == 0 and off.reason == "disabled"


def test_rerank():
    cfg = get_config().homography
    cfg.rerank_top = 3
    order = rerank(np.array([0.9, 0.8, 0.7, 0.6, 0.5]), np.array([0, 50, 0, 400, 50]), cfg)
    assert order.tolist() == [3, 1, 4]  # inliers dominate, retrieval breaks ties
    assert rerank(np.array([0.1, 0.3, 0.2]), np.zeros(3), cfg).tolist() == [1, 2, 0]
    with pytest.raises(InLocError):
        rerank(np.zeros(3), np.zeros(4), cfg)


# ------------------------------------------------------------------------------ batched coarse level
def _brute_mutual(a: np.ndarray, b: np.ndarray) -> set[tuple[int, int]]:
    """Reference: mutual nearest neighbours by full argmax both ways (float64)."""
    S = a.astype(np.float64) @ b.astype(np.float64).T
    ab, ba = S.argmax(1), S.argmax(0)
    return {(i, int(ab[i])) for i in range(len(a)) if ba[ab[i]] == i}


def test_batched_coarse_mutual_nn_equals_per_pair_reference(pair):
    from inloc.matching.coarse_to_fine import CoarseCells, coarse_mutual_nn_many, mutual_best

    rng = np.random.default_rng(0)
    q = _grids(pair[0])
    dbs = [_grids(pair[1]), _grids(cv2.resize(skimage.data.coffee(), (640, 480))), _grids(pair[0])]
    dbs[1].coarse_valid[::3] = False  # images with different numbers of valid cells
    qc = CoarseCells.of(q)
    got = coarse_mutual_nn_many(qc, [CoarseCells.of(g) for g in dbs])
    for g, (pairs, sim) in zip(dbs, got):
        qi, di = np.flatnonzero(q.coarse_valid), np.flatnonzero(g.coarse_valid)
        ref = {(int(qi[i]), int(di[j])) for i, j in _brute_mutual(q.coarse[qi], g.coarse[di])}
        assert {tuple(p) for p in pairs.tolist()} == ref and len(pairs) == len(ref) > 0
        assert np.allclose(sim, np.einsum("ij,ij->i", q.coarse[pairs[:, 0]], g.coarse[pairs[:, 1]]), atol=1e-5)
    assert {tuple(p) for p in got[2][0].tolist()} == {(i, i) for i in np.flatnonzero(q.coarse_valid)}  # itself
    empty = CoarseCells(qc.idx[:0], qc.desc[:0], qc.all_xy, qc.image_size)  # no valid cell: no pairs
    assert [len(p) for p, _ in coarse_mutual_nn_many(qc, [empty, qc])] == [0, len(qc.idx)]
    # ties: equal maxima in a column pair only its first row; padding (<= _NEG / 2) is never matched
    S = np.array([[[1.0, 0.2, -1e9], [1.0, 0.1, -1e9], [0.3, 0.9, -1e9]]], np.float32)
    b, i, j, s = mutual_best(S)
    assert list(zip(i.tolist(), j.tolist())) == [(0, 0), (2, 1)] and np.allclose(s, [1.0, 0.9])
    # binary grids: the +-1 unpacked product ranks as Hamming distance does
    qb, gb = _grids(pair[0], binary=True), _grids(pair[1], binary=True)
    pairs = coarse_mutual_nn_many(CoarseCells.of(qb), [CoarseCells.of(gb)])[0][0]
    qi, di = np.flatnonzero(qb.coarse_valid), np.flatnonzero(gb.coarse_valid)
    D = bz.hamming_distances(qb.coarse[qi], gb.coarse[di])
    for a_, b_ in pairs[rng.choice(len(pairs), 50)]:
        ia, ib = np.searchsorted(qi, a_), np.searchsorted(di, b_)
        assert D[ia, ib] == D[ia].min() == D[:, ib].min()


def test_capped_homography_ransac_counts_inliers_over_all_tentatives(pair):
    cfg = get_config()
    g0, g1 = _grids(pair[0]), _grids(pair[1])
    m = match_coarse_to_fine(g0, g1, cfg.matching)
    full = verify(m, g0.image_size, g1.image_size, len(g1.fine), cfg.homography)
    capped_cfg = get_config().replace(**{"homography.max_tentatives": 100}).homography
    capped = verify(m, g0.image_size, g1.image_size, len(g1.fine), capped_cfg)
    assert len(m) > 400  # the cap really subsamples
    assert capped.n_inliers > 0.9 * full.n_inliers and capped.n_inliers > 100  # counted over all matches
    H = capped.homographies[0] / capped.homographies[0][2, 2]
    inner = np.array([[100, 100], [540, 100], [540, 380], [100, 380]], float)
    assert np.abs(_transfer(H, inner) - _transfer(H_GT, inner)).max() < 3


def test_inlier_matches_keeps_the_two_planes_only():
    """Two planes (two homographies) + random outliers: the P3P input of the authors is the union of the
    accepted homographies' inliers, nothing else; disabled verification passes everything."""
    from inloc.matching.coarse_to_fine import Matches
    from inloc.matching.homography import inlier_matches

    rng = np.random.default_rng(0)
    H1 = np.array([[1.05, 0.02, 12.0], [-0.03, 0.98, -7.0], [1e-5, 2e-5, 1.0]])
    H2 = np.array([[0.9, -0.1, 60.0], [0.08, 1.1, 20.0], [-2e-5, 1e-5, 1.0]])

    def warp(H, x):
        y = np.c_[x, np.ones(len(x))] @ H.T
        return y[:, :2] / y[:, 2:]

    a, b = rng.uniform(0, 600, (300, 2)), rng.uniform(0, 600, (200, 2))
    out_q, out_d = rng.uniform(0, 640, (150, 2)), rng.uniform(0, 640, (150, 2))
    q = np.r_[a, b, out_q].astype(np.float32)
    d = np.r_[warp(H1, a), warp(H2, b), out_d].astype(np.float32)
    m = Matches(
        q, d, np.ones(len(q), np.float32), np.zeros((0, 2), np.int64), np.arange(len(q)), np.arange(len(q)) + 1000
    )
    cfg = get_config().homography
    cfg.threshold_rel, cfg.min_inliers_rel = 3.0 / 640, 0.0  # a tight threshold: few outliers by chance
    kept = inlier_matches(m, (640, 480), (640, 480), 1000, cfg)
    truth = np.r_[np.ones(500, bool), np.zeros(150, bool)]
    got = np.isin(np.arange(len(q)), kept.q_idx)
    assert got[:500].mean() > 0.98 and got[500:].mean() < 0.05
    assert np.array_equal(kept.db_idx, kept.q_idx + 1000)  # the subset keeps the cell indices together
    assert (got & truth).sum() == len(kept) - (got & ~truth).sum()
    cfg.min_inliers_rel = 1.0  # no homography accepted (> 1000 inliers needed): P3P gets nothing
    assert len(inlier_matches(m, (640, 480), (640, 480), 1000, cfg)) == 0
    cfg.enabled = False
    assert len(inlier_matches(m, (640, 480), (640, 480), 1000, cfg)) == len(m)


def test_fine_matches_from_the_batched_coarse_pairs(pair):
    """The localizer hands the fine level the coarse pairs its re-ranking found: the same fine matches as
    recomputing them per image."""
    from inloc.config import MatchingConfig
    from inloc.matching.coarse_to_fine import CoarseCells, coarse_mutual_nn_many, match_coarse_to_fine

    q, dbs = _grids(pair[0]), [_grids(pair[1]), _grids(cv2.resize(skimage.data.coffee(), (640, 480)))]
    got = coarse_mutual_nn_many(CoarseCells.of(q), [CoarseCells.of(g) for g in dbs])
    for g, (pairs, _) in zip(dbs, got):
        a = match_coarse_to_fine(q, g, MatchingConfig())
        b = match_coarse_to_fine(q, g, MatchingConfig(), pairs)
        assert len(a.sim) > 0
        for f in ("q_xy", "db_xy", "sim", "coarse_pairs", "q_idx", "db_idx"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), f
