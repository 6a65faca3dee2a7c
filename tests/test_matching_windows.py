"""Fine-window kernels of coarse-to-fine matching: the compacted windows and the float16 fine level give
exactly the matches of a brute-force reference (issue 13: same qi, di, sim, bit for bit)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from inloc.config import MatchingConfig
from inloc.features.grids import DenseGrids, read_grids, write_grids
from inloc.matching.coarse_to_fine import _windowed_matches, compact_windows, fine_windows, match_coarse_to_fine


def _synthetic_grids(
    rng, binary: bool, valid_frac: float, ch: int = 9, cw: int = 12, ratio: int = 4, D: int = 16
) -> DenseGrids:
    """Regular coarse (stride 16) and fine (stride 16 / ratio) grids laid out like the dense SIFT ones, with
    descriptors on a coarse quantisation (entries k / 4): dot products are exact in float32 whatever the
    summation order, and equal similarities (ties) are frequent."""
    cs, fs = 16.0, 16.0 / ratio
    fh, fw = ch * ratio + 3, cw * ratio + 3  # fine cells beyond the coarse blocks, as real grids
    cxs, cys = 20.0 + cs * np.arange(cw), 20.0 + cs * np.arange(ch)
    fxs, fys = 20.0 - 1.5 * cs + fs * np.arange(fw), 20.0 - 1.5 * cs + fs * np.arange(fh)
    grid = lambda xs, ys: np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2).astype(np.float32)  # noqa: E731
    if binary:
        coarse = rng.integers(0, 256, (ch * cw, D // 8), dtype=np.uint8)
        fine = rng.integers(0, 256, (fh * fw, D // 8), dtype=np.uint8)
    else:
        coarse = (rng.integers(0, 4, (ch * cw, D)) / 4).astype(np.float32)
        fine = (rng.integers(0, 4, (fh * fw, D)) / 4).astype(np.float32)
    return DenseGrids(
        coarse,
        grid(cxs, cys),
        (ch, cw),
        rng.random(ch * cw) < 0.9,
        fine,
        grid(fxs, fys),
        (fh, fw),
        rng.random(fh * fw) < valid_frac,
        (int(fxs[-1]) + 20, int(fys[-1]) + 20),
    )


def _sims(q: DenseGrids, db: DenseGrids) -> np.ndarray:
    """All fine similarities in float64 (exact for the quantised / binary descriptors above)."""
    if q.binary:
        a = np.unpackbits(q.fine, axis=1).astype(np.float64)
        b = np.unpackbits(db.fine, axis=1).astype(np.float64)
        ham = a @ (1 - b).T + (1 - a) @ b.T
        return 1.0 - ham / a.shape[1]
    return q.fine.astype(np.float64) @ db.fine.astype(np.float64).T


def _reference(q, db, Wq, Wd, mutual: bool):
    """Per window pair, loops: each valid row's best column (first in window order on ties); mutual = the
    row holds its column's maximum, and of the rows choosing that column only the first is kept."""
    S = _sims(q, db)
    out = {}
    for wq, wd in zip(Wq, Wd):
        rows, cols = wq[wq >= 0], wd[wd >= 0]
        if len(rows) == 0 or len(cols) == 0:
            continue
        s = S[np.ix_(rows, cols)]
        taken = set()
        for r in range(len(rows)):
            c = int(np.argmax(s[r]))
            if mutual and (s[r, c] < s[:, c].max() or c in taken):
                continue
            taken.add(c)
            out.setdefault((int(rows[r]), int(cols[c])), s[r, c])
    keys = sorted(out, key=lambda k: k[0] * len(db.fine) + k[1])
    return (
        np.array([k[0] for k in keys], np.int64),
        np.array([k[1] for k in keys], np.int64),
        np.array([out[k] for k in keys], np.float32),
    )


def _overlapping_pairs(rng, q: DenseGrids, db: DenseGrids, n: int = 60) -> np.ndarray:
    """Coarse pairs whose windows overlap a lot: a consistent shift over a block of cells, plus random ones."""
    ch, cw = q.coarse_shape
    cells = [(y, x) for y in range(ch - 1) for x in range(cw - 1)]
    shifted = np.array([[y * cw + x, (y + 1) * cw + (x + 1)] for y, x in cells])
    rand = np.stack([rng.integers(0, ch * cw, n), rng.integers(0, ch * cw, n)], 1)
    return np.concatenate([shifted, rand])


@pytest.mark.parametrize("binary", [False, True])
@pytest.mark.parametrize("valid_frac", [0.95, 0.4])
def test_compacted_windows_equal_reference(binary, valid_frac):
    rng = np.random.default_rng(7 + binary + int(10 * valid_frac))
    q, db = _synthetic_grids(rng, binary, valid_frac), _synthetic_grids(rng, binary, valid_frac)
    cp = _overlapping_pairs(rng, q, db)
    Wq, Wd = fine_windows(q, cp[:, 0], 1), fine_windows(db, cp[:, 1], 1)
    for mutual in (True, False):
        ref = _reference(q, db, Wq, Wd, mutual)
        assert len(ref[0]) > 100  # many matches, many ties among them
        for batch in (1, 5, 16, 1024):  # any batching of the compacted windows: the same matches
            got = _windowed_matches(q, db, Wq, Wd, MatchingConfig(mutual=mutual, compact_batch=batch))
            for a, b in zip(got, ref):
                np.testing.assert_array_equal(a, b)


def test_default_matching_runs_without_torch():
    """torch is optional (the cnn extra): the default pipeline's modules and its coarse-to-fine matching
    must not import it (it also costs ~1.8 s at every process start: CLI, batch workers, service)."""
    code = (
        "import sys, numpy as np\n"
        "import inloc.localizer, inloc.cli, inloc.service.app\n"
        "from inloc.config import get_config\n"
        "from inloc.matching.coarse_to_fine import match_coarse_to_fine\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from test_matching_windows import _synthetic_grids\n"
        "rng = np.random.default_rng(0)\n"
        "q, db = _synthetic_grids(rng, False, 0.9), _synthetic_grids(rng, False, 0.9)\n"
        "db = db.__class__(**{**db.__dict__, 'coarse': q.coarse})\n"  # same coarse cells: coarse matches
        "assert len(match_coarse_to_fine(q, db, get_config().matching)) > 0\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_compact_windows_keeps_window_order():
    W = np.array([[5, -1, 3, 9, -1], [-1, -1, -1, -1, -1], [1, 2, 3, 4, 6]])
    C, n = compact_windows(W)
    np.testing.assert_array_equal(n, [3, 0, 5])
    np.testing.assert_array_equal(C, [[5, 3, 9, -1, -1], [-1] * 5, [1, 2, 3, 4, 6]])


@pytest.mark.parametrize("refine", ["none", "parabola"])
def test_float16_fine_level_gives_the_float32_matches(refine, tmp_path):
    rng = np.random.default_rng(3)
    q, db = _synthetic_grids(rng, False, 0.7), _synthetic_grids(rng, False, 0.7)
    db = dataclasses.replace(db, coarse=q.coarse.copy())  # identical coarse level: many coarse matches
    db16 = dataclasses.replace(db, fine=db.fine.astype(np.float16))  # k / 4: exact in float16
    with h5py.File(tmp_path / "g.h5", "w") as f:
        write_grids(f.create_group("g"), db16)
    with h5py.File(tmp_path / "g.h5", "r") as f:
        kept = read_grids(f["g"], fine_float16=True)
        conv = read_grids(f["g"])
    assert kept.fine.dtype == np.float16 and conv.fine.dtype == np.float32 and kept.coarse.dtype == np.float32
    np.testing.assert_array_equal(conv.fine, db.fine)
    for cfg in (MatchingConfig(refine=refine), MatchingConfig(refine=refine, compact_batch=3)):
        a, b = match_coarse_to_fine(q, db, cfg), match_coarse_to_fine(q, kept, cfg)
        assert len(a) > 50
        for x, y in ((a.q_idx, b.q_idx), (a.db_idx, b.db_idx), (a.sim, b.sim), (a.q_xy, b.q_xy), (a.db_xy, b.db_xy)):
            np.testing.assert_array_equal(x, y)


def test_read_grids_reports_what_is_missing(tmp_path):
    from inloc.errors import InLocError

    g = _synthetic_grids(np.random.default_rng(0), False, 0.5)
    with h5py.File(tmp_path / "g.h5", "w") as f:
        for name in ("no_fine_xy", "no_attr"):
            write_grids(f.create_group(name), g)
        del f["no_fine_xy/fine_xy"]
        del f["no_attr"].attrs["fine_shape"]
    with h5py.File(tmp_path / "g.h5", "r") as f:
        with pytest.raises(InLocError, match="fine_xy"):
            read_grids(f["no_fine_xy"], coarse_only=True)  # checked even when not read
        with pytest.raises(InLocError, match="attributes"):
            read_grids(f["no_attr"])
