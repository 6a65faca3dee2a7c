"""Coarse-to-fine dense matching (paper sec. 4.2), batched over coarse matches.

1. mutual nearest neighbours over all valid coarse cells of the two images;
2. for each coarse match, mutual NN among the valid fine cells whose centres lie under the
   (2n+1)^2 coarse neighbourhood of the matched cell, on each side (3x3 coarse = 6x6 fine cells at a
   2:1 stride ratio); the windows, cut to their valid cells, are batched by similar length;
3. duplicate fine pairs removed;
4. optional sub-cell refinement ("parabola"): match positions are otherwise quantised to fine-cell
   centres; a 1-D parabola through the similarities of a cell to the matched cell's two neighbours
   along x (and y) locates the similarity peak between cells, and moves the database point.

Float descriptors: similarity = dot product of L2-normalised vectors (same order as L2 distance).
Binary (packed) descriptors: similarity = 1 - Hamming / bits.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..config import MatchingConfig
from ..errors import InLocError
from ..features.binarize import hamming_distances
from ..features.grids import DenseGrids
from .mutual import _NEG, masked_mutual_best, mutual_best  # noqa: F401 (mutual_best: re-exported)


@dataclass
class Matches:
    """Tentative correspondences between a query and a database image (original pixels)."""

    q_xy: np.ndarray  # (M, 2) float32
    db_xy: np.ndarray  # (M, 2) float32
    sim: np.ndarray  # (M,) float32 similarity (higher = better)
    coarse_pairs: np.ndarray  # (Mc, 2) int64 (query coarse cell, database coarse cell)
    q_idx: np.ndarray | None = None  # (M,) fine cell indices
    db_idx: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.q_xy)

    def subset(self, mask: np.ndarray) -> "Matches":
        sel = lambda a: None if a is None else a[mask]  # noqa: E731
        return Matches(
            self.q_xy[mask], self.db_xy[mask], self.sim[mask], self.coarse_pairs, sel(self.q_idx), sel(self.db_idx)
        )


def _empty(coarse_pairs: np.ndarray | None = None) -> Matches:
    z = np.zeros((0, 2), np.float32)
    e = np.zeros(0, np.int64)
    cp = np.zeros((0, 2), np.int64) if coarse_pairs is None else coarse_pairs
    return Matches(z, z.copy(), np.zeros(0, np.float32), cp, e, e.copy())


# ------------------------------------------------------------------------------ coarse level
@dataclass
class CoarseCells:
    """The valid coarse cells of one image, ready for batched matching (what a Localizer caches)."""

    idx: np.ndarray  # (n,) indices of the valid cells in the coarse grid
    desc: np.ndarray  # (n, D) float32, L2-normalised; binary grids unpacked to +-1 (<a, b> = D - 2 Hamming)
    all_xy: np.ndarray  # (n_cells, 2) float32 centres of every coarse cell (original pixels)
    image_size: tuple[int, int]  # (w, h) of the image

    @property
    def n_cells(self) -> int:
        return len(self.all_xy)

    @classmethod
    def of(cls, g: DenseGrids) -> "CoarseCells":
        idx = np.flatnonzero(g.coarse_valid)
        d = g.coarse[idx]
        d = np.unpackbits(d, axis=1).astype(np.float32) * 2 - 1 if g.binary else np.asarray(d, np.float32)
        return cls(idx, np.ascontiguousarray(d), g.coarse_xy, g.image_size)

    def nbytes(self) -> int:
        return self.idx.nbytes + self.desc.nbytes + self.all_xy.nbytes


def coarse_mutual_nn_many(q: CoarseCells, dbs: Sequence[CoarseCells]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Coarse mutual-NN pairs (query cell, database cell) and their similarities, of one query against
    each of many database images: one (1, Na, Nb) matrix product per image (numpy's BLAS; batching images
    into one padded product was measured 2x slower, torch's BLAS 1.6-1.8x slower)."""
    out: list[tuple[np.ndarray, np.ndarray]] = []
    empty = (np.zeros((0, 2), np.int64), np.zeros(0, np.float32))
    for c in dbs:
        n = len(c.idx)
        if len(q.idx) == 0 or n == 0:
            out.append(empty)
            continue
        S = np.matmul(q.desc, c.desc[None].transpose(0, 2, 1))  # (1, Na, n)
        _, i, j, sim = masked_mutual_best(S, np.ones(S.shape[:2], bool), np.ones((1, n), bool))
        out.append((np.stack([q.idx[i], c.idx[j]], 1).astype(np.int64), sim.astype(np.float32)))
    return out


def coarse_mutual_nn(q: DenseGrids, db: DenseGrids) -> np.ndarray:
    """(Mc, 2) mutual-NN pairs of valid coarse cells (query index, database index)."""
    if q.binary != db.binary:
        raise InLocError("coarse_mutual_nn: one grid is binary, the other float")
    return coarse_mutual_nn_many(CoarseCells.of(q), [CoarseCells.of(db)])[0][0]


def coarse_matches(q: DenseGrids, db: DenseGrids) -> Matches:
    """The coarse level alone as Matches (cell centres): cheap evidence for re-ranking a long shortlist."""
    return coarse_cell_matches(q, coarse_mutual_nn(q, db), db.coarse_xy)


def coarse_cell_matches(
    q: DenseGrids, pairs: np.ndarray, db_coarse_xy: np.ndarray, sim: np.ndarray | None = None
) -> Matches:
    """Matches at the coarse cell centres of ``pairs`` (query cell, database cell)."""
    if len(pairs) == 0:
        return _empty(pairs)
    qi, di = pairs[:, 0], pairs[:, 1]
    s = np.ones(len(pairs), np.float32) if sim is None else np.asarray(sim, np.float32)
    return Matches(q.coarse_xy[qi], db_coarse_xy[di], s, pairs, qi, di)


# ------------------------------------------------------------------------------ fine windows
def _axis_windows(c: np.ndarray, f: np.ndarray, cs: float, fs: float, n: int) -> np.ndarray:
    """Per coarse coordinate, the K fine indices whose centres lie in [c - R, c + R), -1 outside."""
    R = (n + 0.5) * cs
    K = max(1, int(np.ceil(2 * R / fs - 1e-6)))
    start = np.ceil((c - R - f[0]) / fs - 1e-6).astype(np.int64)
    idx = start[:, None] + np.arange(K)[None, :]
    idx[(idx < 0) | (idx >= len(f))] = -1
    return idx


def fine_windows(g: DenseGrids, coarse_idx: np.ndarray, n: int) -> np.ndarray:
    """(M, K) fine-cell indices under the (2n+1)^2 coarse neighbourhood of each coarse cell; -1 = none."""
    cxs, cys, csx, csy = g.axes("coarse")
    fxs, fys, fsx, fsy = g.axes("fine")
    gw_c = g.coarse_shape[1]
    gw_f = g.fine_shape[1]
    ix = _axis_windows(cxs, fxs, csx, fsx, n)[coarse_idx % gw_c]  # (M, Kx)
    iy = _axis_windows(cys, fys, csy, fsy, n)[coarse_idx // gw_c]  # (M, Ky)
    W = iy[:, :, None] * gw_f + ix[:, None, :]
    W[(iy[:, :, None] < 0) | (ix[:, None, :] < 0)] = -1
    W = W.reshape(len(coarse_idx), -1)
    W[W >= 0] = np.where(g.fine_valid[W[W >= 0]], W[W >= 0], -1)
    return W


def _fine_f32(g: DenseGrids) -> np.ndarray:
    """Fine descriptors as float32 rows whose dot products give the similarity: binary grids unpacked to
    +-1 (Hamming similarity 1 - h/bits = (1 + <a, b>/bits) / 2, see ``_window_sims``)."""
    if g.binary:
        return np.unpackbits(g.fine, axis=1).astype(np.float32) * 2 - 1
    return np.asarray(g.fine, np.float32)  # float16 -> float32 is exact


def _rows_f32(g: DenseGrids, W: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The float32 rows the windows ``W`` compare, and the map from fine-cell index to row (index -1 and
    cells outside ``W`` map to -1; None = identity, a float32 grid used as it is). Binary grids are
    unpacked and float16 ones (``read_grids(fine_float16=True)``) converted on the windows' cells only: the
    same rows as converting the whole grid (float16 -> float32 is exact), without the whole-grid pass."""
    if not g.binary and g.fine.dtype != np.float16:
        return _fine_f32(g), None
    mask = np.zeros(len(g.fine) + 1, bool)
    mask[W] = True  # (W = -1 marks the extra last entry)
    mask[-1] = False
    used = np.flatnonzero(mask)
    lut = np.full(len(g.fine) + 1, -1, np.int64)  # lut[-1] (a -1 entry of W) stays -1
    lut[used] = np.arange(len(used))
    rows = np.take(g.fine, used, axis=0)
    if g.binary:
        return np.unpackbits(rows, axis=1).astype(np.float32) * 2 - 1, lut
    return rows.astype(np.float32), lut


def _fine_as_f32(g: DenseGrids) -> DenseGrids:
    if g.fine.dtype != np.float16:
        return g
    return dataclasses.replace(g, fine=g.fine.astype(np.float32))


def _gather(f: np.ndarray, W: np.ndarray) -> np.ndarray:
    """(M, K, D) rows ``W`` of ``f`` (-1 read as row 0)."""
    return np.take(f, np.maximum(W, 0).ravel(), axis=0).reshape(*W.shape, f.shape[1])


def _window_sims(
    q: DenseGrids,
    db: DenseGrids,
    Wq: np.ndarray,
    Wd: np.ndarray,
    fq: np.ndarray | None = None,
    fd: np.ndarray | None = None,
) -> np.ndarray:
    """(M, Kq, Kd) similarities between the fine cells of paired windows (-1 cells read as row 0: the
    caller masks them, ``masked_mutual_best``). ``fq`` / ``fd``: the grids' ``_fine_f32`` rows when
    already computed. One batched ``np.matmul`` (numpy's BLAS)."""
    # Hamming similarity 1 - h/bits = (1 + <a, b>/bits) / 2 for +-1 vectors: unpacking the bits lets the
    # same batched matmul as the float path do the work (numpy XOR + popcount was 2-5x slower)
    fq = _fine_f32(q) if fq is None else fq
    fd = _fine_f32(db) if fd is None else fd
    A, B = _gather(fq, Wq), _gather(fd, Wd)
    S = np.matmul(A, B.transpose(0, 2, 1))
    if q.binary:
        S = np.float32(0.5) + S * np.float32(0.5 / (q.fine.shape[1] * 8))
    return S


def _fine_mutual(S: np.ndarray, Wq: np.ndarray, Wd: np.ndarray, vq: np.ndarray, vd: np.ndarray, mutual: bool):
    m, i, j, best = masked_mutual_best(S, vq, vd, mutual)
    return Wq[m, i], Wd[m, j], best


def compact_windows(W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each window's valid cells first, in their window order (the -1 entries last), and their counts.

    Mutual NN inside a window pair depends only on its valid cells and their order (first on ties), so the
    compacted windows, cut to the longest one, give the same pairs at a fraction of the products where
    many cells are invalid (synthetic views: ~2/3 of the fine cells are low-contrast)."""
    order = np.argsort(W < 0, axis=1, kind="stable")
    return np.take_along_axis(W, order, 1), (W >= 0).sum(1)


# ------------------------------------------------------------------------------ sub-cell refinement
def _sims_to(g_feat: np.ndarray, ref: np.ndarray, idx: np.ndarray, binary: bool) -> np.ndarray:
    """Similarity of descriptors ``ref`` (M, D) to cells ``idx`` (M, k) of ``g_feat``; -inf where idx < 0."""
    F = g_feat[np.maximum(idx, 0)]
    if binary:
        s = 1.0 - hamming_distances(ref[:, None, :], F)[:, 0, :] / (ref.shape[1] * 8)
    else:
        s = np.einsum("mkd,md->mk", F, ref)
    return np.where(idx >= 0, s, -np.inf)


def _neighbours(g: DenseGrids, idx: np.ndarray) -> np.ndarray:
    """(M, 4) fine-cell indices of the left, right, up, down neighbours; -1 outside / invalid."""
    gh, gw = g.fine_shape
    r, c = idx // gw, idx % gw
    rr = np.stack([r, r, r - 1, r + 1], 1)
    cc = np.stack([c - 1, c + 1, c, c], 1)
    nb = np.where((rr >= 0) & (rr < gh) & (cc >= 0) & (cc < gw), rr * gw + cc, -1)
    return np.where(g.fine_valid[np.maximum(nb, 0)] & (nb >= 0), nb, -1)


def _parabola_offsets(
    g_other: DenseGrids, ref_feat: np.ndarray, idx: np.ndarray, s0: np.ndarray, binary: bool
) -> np.ndarray:
    """(M, 2) sub-cell peak offsets (in cells, |o| <= 0.5) around cells ``idx`` of ``g_other``."""
    s = _sims_to(g_other.fine, ref_feat, _neighbours(g_other, idx), binary)
    lo, hi = s[:, [0, 2]], s[:, [1, 3]]
    den = lo - 2 * s0[:, None] + hi
    with np.errstate(invalid="ignore", divide="ignore"):
        o = 0.5 * (lo - hi) / den
    o = np.where(np.isfinite(o) & (den < 0), o, 0.0)
    return np.clip(o, -0.5, 0.5)


def refine_subcell(
    q: DenseGrids, db: DenseGrids, qi: np.ndarray, di: np.ndarray, s0: np.ndarray, mode: str
) -> tuple[np.ndarray, np.ndarray]:
    """Refined (q_xy, db_xy) of fine matches ``qi <-> di``: ``mode`` (``matching.refine``) "none" or
    "parabola" (see the module docstring)."""
    q_xy = q.fine_xy[qi].astype(np.float64)
    db_xy = db.fine_xy[di].astype(np.float64)
    if mode == "none" or len(qi) == 0:
        return q_xy.astype(np.float32), db_xy.astype(np.float32)
    _, _, dsx, dsy = db.axes("fine")
    od = _parabola_offsets(db, q.fine[qi], di, s0, q.binary) * (dsx, dsy)
    return q_xy.astype(np.float32), (db_xy + od).astype(np.float32)


# ------------------------------------------------------------------------------ fine level
def _windowed_matches(
    q: DenseGrids, db: DenseGrids, Wq_all: np.ndarray, Wd_all: np.ndarray, cfg: MatchingConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual NN inside each pair of windows, batched; unique (query cell, db cell) pairs, by cell index.

    The windows are compacted to their valid cells (:func:`compact_windows`) and batched
    ``cfg.compact_batch`` pairs at a time by similar length (each batch cut to its longest window): the
    pairs and similarities of uncompacted windows (each is the same float32 dot product whichever batch
    computes it), with far fewer products where cells are invalid."""
    (fq, lq), (fd, ld) = _rows_f32(q, Wq_all), _rows_f32(db, Wd_all)
    if len(fq) == 0 or len(fd) == 0:  # no valid cell in any window
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    (Wq_all, nq), (Wd_all, nd) = compact_windows(Wq_all), compact_windows(Wd_all)
    keep = np.flatnonzero((nq > 0) & (nd > 0))  # a window pair without valid cells gives nothing
    order = keep[np.argsort(nq[keep] * nd[keep], kind="stable")]
    step = cfg.compact_batch
    batches = [order[s : s + step] for s in range(0, len(order), step)]
    cut = [(int(nq[b].max()), int(nd[b].max())) for b in batches]
    batches = [(Wq_all[b, :kq], Wd_all[b, :kd]) for b, (kq, kd) in zip(batches, cut)]
    out_q, out_d, out_s = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros(0, np.float32)]
    for Wq, Wd in batches:
        S = _window_sims(q, db, Wq if lq is None else lq[Wq], Wd if ld is None else ld[Wd], fq, fd)
        a, b, sim = _fine_mutual(S, Wq, Wd, Wq >= 0, Wd >= 0, cfg.mutual)
        out_q.append(a)
        out_d.append(b)
        out_s.append(sim)
    qi, di, sim = np.concatenate(out_q), np.concatenate(out_d), np.concatenate(out_s)
    _, first = np.unique(qi * len(db.fine) + di, return_index=True)
    return qi[first], di[first], sim[first].astype(np.float32)


# ------------------------------------------------------------------------------ entry point
def match_coarse_to_fine(
    q: DenseGrids, db: DenseGrids, cfg: MatchingConfig, coarse_pairs: np.ndarray | None = None
) -> Matches:
    """Dense coarse-to-fine matches between query grids ``q`` and database grids ``db``.

    A float16 fine level (a database grid read with ``fine_float16``) gives the same matches as its
    float32 conversion. ``coarse_pairs``: this pair's ``coarse_mutual_nn``, when already computed (the
    localizer's coarse re-ranking finds them for the whole shortlist).
    """
    if q.binary != db.binary or q.coarse.shape[1] != db.coarse.shape[1] or q.fine.shape[1] != db.fine.shape[1]:
        raise InLocError(
            f"incompatible grids: query {q.coarse.dtype}{q.coarse.shape[1:]} / "
            f"{q.fine.shape[1:]}, database {db.coarse.dtype}{db.coarse.shape[1:]} / "
            f"{db.fine.shape[1:]}"
        )
    cp = coarse_mutual_nn(q, db) if coarse_pairs is None else coarse_pairs
    if len(cp) == 0:
        return _empty(cp)
    n = cfg.coarse_neighbourhood
    qi, di, sim = _windowed_matches(q, db, fine_windows(q, cp[:, 0], n), fine_windows(db, cp[:, 1], n), cfg)
    if len(qi) == 0:
        return _empty(cp)
    if cfg.refine != "none":  # the sub-cell fit reads neighbouring cells' descriptors in float32
        q, db = _fine_as_f32(q), _fine_as_f32(db)
    q_xy, db_xy = refine_subcell(q, db, qi, di, sim, cfg.refine)
    return Matches(q_xy, db_xy, sim, cp, qi, di)
