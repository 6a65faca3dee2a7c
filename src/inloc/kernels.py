"""Compiled inner loops (numba) of a few per-pixel / per-point passes, bit for bit the numpy code they replace.

numpy runs these passes as a chain of whole-array operations, each a fresh temporary that is written and read
back (for DensePV's renderings: 1.3 M points, ~15 passes). One compiled loop does the same float32 operations
per element in one pass:

- :func:`orientation_shares`: dense SIFT's split of each pixel's gradient magnitude between its two nearest
  orientation planes (``inloc.features.dense_sift.orientation_planes``);
- :func:`zbuffer`: the point renderer's projection, nearest-point depth test and colour write, the last
  of equal-depth points winning (``inloc.verify.render.render_points``);
- :func:`cells_in_order`: DensePV's frustum culling, the points of the visible cells in their stored order
  (``inloc.verify.points.culled``);
- :func:`sift_histograms`: dense SIFT's 4 x 4 spatial bins sampled from the filtered planes into the
  descriptor layout (``inloc.features.dense_sift.dense_sift``);
- :func:`mutual_best`: the mutual nearest neighbours of the coarse level and of the fine windows, with the
  invalid cells' masking (``inloc.matching.coarse_to_fine.mutual_best``).

Both give the same arrays as the numpy path (tests compare them on random and real-like inputs): the same
IEEE float32 operations in the same order (no fast-math, so no fused multiply-adds or reassociation), and the
magnitude as ``float32(sqrt(double(x)^2 + double(y)^2))``, which is glibc's float hypot (the numpy path's
``np.hypot``). So choosing a path changes the speed, never a result. numba is imported on first use; compiling
the loops takes ~1.5 s once per machine (cached in ``__pycache__``). ``INLOC_KERNELS=numpy`` (or :func:`use`)
selects the numpy path, and it is used when numba is missing.
"""
from __future__ import annotations

import os
import threading
from typing import Callable

import numpy as np

N_ORI = 8
_lock = threading.Lock()
_compiled: dict[str, Callable] = {}
_choice: list[str] = [os.environ.get("INLOC_KERNELS", "numba")]


def use(name: str) -> None:
    """Select the path: ``"numba"`` (compiled, the default when numba is installed) or ``"numpy"``."""
    if name not in ("numba", "numpy"):
        raise ValueError(f"kernels: 'numba' or 'numpy', got {name!r}")
    _choice[0] = name


def enabled() -> bool:
    """True when the compiled kernels are used (selected and numba importable)."""
    return _choice[0] == "numba" and _kernels() is not None


def _kernels() -> dict[str, Callable] | None:
    with _lock:
        if not _compiled:
            try:
                _compiled.update(_compile())
            except ImportError:
                _compiled["missing"] = None  # no numba: the numpy path, once decided
        return None if "missing" in _compiled else _compiled


def _compile() -> dict[str, Callable]:
    import numba

    # cache=True: compiled once per machine into __pycache__, so later processes (workers) load it
    jit = numba.njit(nogil=True, cache=True)
    two_pi = np.float32(2 * np.pi)
    scale = np.float32(N_ORI / (2 * np.pi))

    @jit
    def shares(t, gx, gy, planes):
        zero, one = np.float32(0.0), np.float32(1.0)
        h, w = t.shape
        for i in range(h):
            for j in range(w):
                a, b = np.float64(gx[i, j]), np.float64(gy[i, j])
                mag = np.float32(np.sqrt(a * a + b * b))
                v = t[i, j]
                if v < zero:
                    v = v + two_pi
                v = (v + zero) * scale  # + 0 turns -0 into +0, as the numpy path
                f = np.floor(v)
                w1 = v - f
                b0 = np.int64(f)
                if b0 == N_ORI:
                    b0 = 0
                planes[b0, i, j] = (one - w1) * mag
                planes[b0 + 1 if b0 + 1 < N_ORI else 0, i, j] = mag * w1

    @jit
    def zbuf(p, rgb, w, h, splat, near, depth, img, where):
        r = splat // 2
        # ``where``: each drawn point's pixel, v * w + u (splat 1) or (v0 + r) << 32 | (u0 + r) in the
        # splat-padded image; -1 = not drawn
        one = np.float32(1.0)
        lo_u, hi_u = np.float32(-r - 0.5), np.float32(w + r - 0.5)
        lo_v, hi_v = np.float32(-r - 0.5), np.float32(h + r - 0.5)
        for i in range(p.shape[0]):  # 1: the nearest depth per pixel
            z = p[i, 2]
            inv = one / z
            x, y = p[i, 0] * inv, p[i, 1] * inv
            if not (z > near and x >= lo_u and x < hi_u and y >= lo_v and y < hi_v):
                where[i] = -1
                continue
            u0 = min(max(np.int64(np.rint(x)), -r), w - 1 + r)
            v0 = min(max(np.int64(np.rint(y)), -r), h - 1 + r)
            if splat == 1:  # (the general loops below run ~2x slower for one pixel)
                k = v0 * w + u0
                where[i] = k
                if z < depth[k]:
                    depth[k] = z
                continue
            where[i] = ((v0 + r) << 32) | (u0 + r)  # (no division to decode it: ~25 cycles each)
            for v in range(max(v0 - r, 0), min(v0 - r + splat, h)):
                for u in range(max(u0 - r, 0), min(u0 - r + splat, w)):
                    if z < depth[v * w + u]:
                        depth[v * w + u] = z
        for i in range(p.shape[0]):  # 2: the colours of the points at that depth, in order (the last wins)
            c = where[i]
            if c < 0:
                continue
            z = p[i, 2]
            if splat == 1:
                if z == depth[c]:
                    img[c, 0], img[c, 1], img[c, 2] = rgb[i, 0], rgb[i, 1], rgb[i, 2]
                continue
            v0, u0 = (c >> 32) - r, (c & 0xFFFFFFFF) - r
            for v in range(max(v0 - r, 0), min(v0 - r + splat, h)):
                for u in range(max(u0 - r, 0), min(u0 - r + splat, w)):
                    k = v * w + u
                    if z == depth[k]:
                        img[k, 0], img[k, 1], img[k, 2] = rgb[i, 0], rgb[i, 1], rgb[i, 2]

    @jit
    def cells_in_order(order, first, last, k, xyz, rgb, hit):
        """The points of the cells ``first[c]:last[c]`` (ranges of ``order``) among the first ``k``, in their
        stored order: a mark per point, then one scan of the marks that copies and clears them."""
        for c in range(len(first)):
            for j in range(first[c], last[c]):
                hit[order[j]] = True
        n = 0
        for i in range(k):
            n += hit[i]
        out_xyz, out_rgb = np.empty((n, 3), np.float32), np.empty((n, 3), np.uint8)
        m = 0
        for i in range(len(hit)):
            if hit[i]:
                if i < k:
                    out_xyz[m, 0], out_xyz[m, 1], out_xyz[m, 2] = xyz[i, 0], xyz[i, 1], xyz[i, 2]
                    out_rgb[m, 0], out_rgb[m, 1], out_rgb[m, 2] = rgb[i, 0], rgb[i, 1], rgb[i, 2]
                    m += 1
                hit[i] = False
        return out_xyz, out_rgb

    @jit
    def mutual(S, vq, vd, want_mutual, neg_half):
        """``mutual_best`` of ``S`` with rows ``~vq`` and columns ``~vd`` treated as invalid (as the numpy path
        after masking them with _NEG): each valid row's first best column, kept when it is also the
        column's best and the column's first such row; the value of the first best entry itself."""
        nb, na, nd = S.shape
        ob, oi, oj = np.empty(nb * na, np.int64), np.empty(nb * na, np.int64), np.empty(nb * na, np.int64)
        osim = np.empty(nb * na, S.dtype)
        colmax, taken, row = np.empty(nd, S.dtype), np.zeros(nd, np.bool_), np.empty(nd, S.dtype)
        ninf = np.float32(-np.inf)
        n = 0
        for b in range(nb):
            for j in range(nd):
                colmax[j] = ninf
                taken[j] = False
            if want_mutual:  # branch-free max over the valid entries: the loop vectorises
                for i in range(na):
                    if vq[b, i]:
                        for j in range(nd):
                            colmax[j] = max(colmax[j], S[b, i, j] if vd[b, j] else ninf)
            for i in range(na):
                if not vq[b, i]:
                    continue
                best = ninf
                for j in range(nd):
                    row[j] = S[b, i, j] if vd[b, j] else ninf
                    best = max(best, row[j])
                if not best > neg_half:
                    continue
                j = 0
                while row[j] != best:  # the first best column (as argmax)
                    j += 1
                if want_mutual:
                    if row[j] < colmax[j] or taken[j]:
                        continue
                    taken[j] = True
                ob[n], oi[n], oj[n], osim[n] = b, i, j, row[j]
                n += 1
        return ob[:n], oi[:n], oj[:n], osim[:n]

    @jit
    def histograms(planes, ys, xs, bin_size, wprod, out):
        """out[i, (by * 4 + bx) * 8 + o] = planes[o, ys[i] + by * bin, xs[i] + bx * bin] * wprod[by, bx]."""
        n_ori, nbins = planes.shape[0], wprod.shape[0]
        for i in range(len(ys)):
            for by in range(nbins):
                y = ys[i] + by * bin_size
                for bx in range(nbins):
                    x, wt, d = xs[i] + bx * bin_size, wprod[by, bx], (by * nbins + bx) * n_ori
                    for o in range(n_ori):
                        out[i, d + o] = planes[o, y, x] * wt

    return {"shares": shares, "zbuffer": zbuf, "cells": cells_in_order, "mutual": mutual,
            "histograms": histograms}


def orientation_shares(t: np.ndarray, gx: np.ndarray, gy: np.ndarray, planes: np.ndarray) -> None:
    """Write into ``planes`` (8, H, W), zeros, each pixel's two bilinear shares of its gradient magnitude
    (``t`` = ``np.arctan2(gy, gx)``, all float32 H x W)."""
    _kernels()["shares"](t, gx, gy, planes)


def zbuffer(p: np.ndarray, rgb: np.ndarray, width: int, height: int, splat: int, near: float,
            depth: np.ndarray, img: np.ndarray) -> None:
    """Render projected points ``p`` (N, 3) float32 (u z, v z, z) with colours ``rgb`` (N, 3) uint8 into
    ``depth`` (H*W,) float32, inf, and ``img`` (H*W, 3) uint8, zeros; points with z <= ``near`` are dropped."""
    _kernels()["zbuffer"](p, rgb, width, height, splat, np.float32(near), depth, img, _scratch(len(p)))


def cells_in_order(order: np.ndarray, first: np.ndarray, last: np.ndarray, k: int, xyz: np.ndarray,
                   rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xyz, rgb) of the points at positions ``order[first[c]:last[c]]`` (every c) that are below ``k``, in
    ascending position: ``xyz`` (N, 3) float32 and ``rgb`` (N, 3) uint8, C-contiguous."""
    hit = getattr(_local, "hit", None)
    if hit is None or len(hit) != len(order):  # all False between calls (the kernel clears its marks)
        hit = _local.hit = np.zeros(len(order), np.bool_)
    try:
        return _kernels()["cells"](order, first, last, k, xyz, rgb, hit)
    except BaseException:  # (e.g. no memory for the output): marks may be left, start from a clean array
        _local.hit = None
        raise


def sift_histograms(planes: np.ndarray, ys: np.ndarray, xs: np.ndarray, bin_size: int, wprod: np.ndarray
                    ) -> np.ndarray:
    """(n, 128) raw dense SIFT histograms whose first bin sits at pixel (ys[i], xs[i]) of the filtered
    orientation ``planes`` (8, H, W), bin (by, bx) weighted by ``wprod[by, bx]`` (float32 4 x 4), in the
    descriptor layout (by, bx, orientation): written in that order, with no transposing copy."""
    out = np.empty((len(ys), wprod.size * planes.shape[0]), np.float32)
    _kernels()["histograms"](planes, np.asarray(ys, np.int64), np.asarray(xs, np.int64), int(bin_size),
                             np.ascontiguousarray(wprod, np.float32), out)
    return out


def mutual_best(S: np.ndarray, valid_rows: np.ndarray, valid_cols: np.ndarray, mutual: bool, neg: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``inloc.matching.coarse_to_fine.mutual_best`` of ``S`` (B, Na, Nb) float32 whose invalid rows
    (``valid_rows`` (B, Na) False) and columns (``valid_cols`` (B, Nb)) are set to ``neg``, without writing
    them: (b, i, j, sim)."""
    return _kernels()["mutual"](S, valid_rows, valid_cols, mutual, np.float32(neg / 2))


_local = threading.local()


def _scratch(n: int) -> np.ndarray:
    """An int64 work array of ``n`` items, kept per thread across calls: a fresh one of ~10 MB a rendering
    would cost a page fault per 4 KB page."""
    buf = getattr(_local, "buf", None)
    if buf is None or len(buf) < n:
        buf = _local.buf = np.empty(max(n, 1), np.int64)
    return buf[:n]
