"""Dense SIFT / RootSIFT on a regular grid (VLFeat ``vl_dsift`` "fast" mode, vectorised numpy + OpenCV).

Written by hand because no maintained Python package provides VLFeat's dense SIFT (cyvlfeat needs a
compiled VLFeat; OpenCV's SIFT computes descriptors at keypoints with its own scale/orientation
normalisation). One function serves DenseVLAD, the DensePE grids and DensePV's DenseRootSIFT.

Definition (per descriptor: 4x4 spatial bins of ``bin_size`` px, 8 orientations, 128-D):
  1. optional Gaussian smoothing (sigma = ``smooth_sigma``);
  2. gradients by central differences; orientation ``atan2(gy, gx)`` (y down) split bilinearly between
     the two nearest of 8 orientation bins, weighted by the gradient magnitude;
  3. each orientation plane is convolved with the separable triangular kernel
     ``max(0, 1 - |dx|/bin_size)`` (bilinear spatial binning; peak 1, i.e. not normalised) and sampled
     at the 4x4 bin centres;
  4. "fast" (flat) window: every bin is multiplied by one Gaussian weight ``exp(-o^2 / (2 w^2))`` where
     ``o`` is the bin centre's offset in bins from the descriptor centre and ``w = 2`` (VLFeat's default
     window size);
  5. raw descriptor norm < ``contrast_threshold`` -> descriptor zeroed (the norm is reported); else L2
     normalise, clamp at 0.2, L2 normalise; RootSIFT: ``sqrt(d / (|d|_1 + 1e-12))``.
     ``contrast="mass"``: the contrast is VLFeat's ``norm`` (what ``vl_phow``'s ContrastThreshold tests):
     the sum of the raw entries divided by ``(3 * bin_size + 1)^2``, instead of the raw L2 norm.
Grid: bin centres of the first descriptor at pixel 0 (VLFeat's default bounds); descriptor centres at
``1.5 * bin_size + k * step`` along each axis, as many as fit so that the last bin centre is inside.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .. import kernels
from ..errors import InLocError
from ..threads import thread_map

N_ORI = 8
N_BINS = 4
WINDOW_SIZE = 2.0


@dataclass(frozen=True)
class DenseDescriptors:
    desc: np.ndarray  # (ny, nx, 128) float32
    xs: np.ndarray  # (nx,) descriptor centre x (pixels)
    ys: np.ndarray  # (ny,) descriptor centre y
    norm: np.ndarray  # (ny, nx) raw (pre-normalisation) descriptor norm: the contrast

    @property
    def grid_shape(self) -> tuple[int, int]:
        return self.desc.shape[:2]

    def centres(self) -> np.ndarray:
        """(ny*nx, 2) (x, y) centres in row-major cell order."""
        X, Y = np.meshgrid(self.xs, self.ys)
        return np.stack([X.ravel(), Y.ravel()], axis=1)


def to_gray(img: np.ndarray) -> np.ndarray:
    """RGB uint8/float -> float32 gray in [0, 1] (uint8) or unchanged scale (float)."""
    a = np.asarray(img)
    if a.ndim == 3:
        a = cv2.cvtColor(a if a.dtype == np.uint8 else a.astype(np.float32), cv2.COLOR_RGB2GRAY)
    a = a.astype(np.float32)
    return a / 255.0 if np.asarray(img).dtype == np.uint8 else a


def gradient(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.gradient`` of a 2-D float32 image, (gy, gx), bit for bit (central differences halved, one-sided
    at the borders), without its generic-axis overhead (~4x faster at 504x378)."""
    gy, gx = np.empty_like(g), np.empty_like(g)
    for d, a in ((gy, g), (gx.T, g.T)):  # the x pass on transposed views
        if a.shape[0] < 2:
            raise InLocError(f"dense_sift: image {g.shape} too small for gradients")
        np.subtract(a[2:], a[:-2], out=d[1:-1])
        d[1:-1] /= 2.0
        np.subtract(a[1], a[0], out=d[0])
        np.subtract(a[-1], a[-2], out=d[-1])
    return gy, gx


def orientation_planes(gray: np.ndarray, smooth_sigma: float | None = None) -> np.ndarray:
    """(8, H, W) gradient magnitude split over 8 orientation bins (steps 1-2 above)."""
    g = np.asarray(gray, np.float32)
    if smooth_sigma and smooth_sigma > 0:
        g = cv2.GaussianBlur(g, (0, 0), float(smooth_sigma), borderType=cv2.BORDER_REPLICATE)
    gy, gx = gradient(g)
    # orientation in bins [0, N_ORI]: the float32 operations of ``(arctan2 % 2 pi) * N_ORI / 2 pi`` (numpy's
    # remainder adds 2 pi to negatives and makes -0 +0), without its slow fmod: results are bit-identical
    t = np.arctan2(gy, gx)
    if kernels.enabled():  # the same planes, the steps below in one compiled pass
        planes = np.zeros((N_ORI,) + g.shape, np.float32)
        _shares_kernel(t, gx, gy, planes)
        return planes
    np.add(t, np.float32(2 * np.pi), out=t, where=t < 0)
    t += np.float32(0)
    t *= np.float32(N_ORI / (2 * np.pi))
    mag = np.hypot(gx, gy)
    f = np.floor(t)
    w1 = np.subtract(t, f, out=t)  # share of the upper bin (exact: t and floor(t) are close)
    b0 = f.astype(np.int8)
    b0[b0 == N_ORI] = 0  # t rounded up to N_ORI: bin 0
    lower = np.subtract(1, w1, out=f)
    lower *= mag
    upper = np.multiply(mag, w1, out=mag)
    # each pixel's two bilinear shares into planes b0 and b0 + 1: products with the one-hot masks are
    # exact (x * 1, x * 0, x + 0) and ~4x faster than fancy-index scattering
    planes = np.empty((N_ORI,) + g.shape, np.float32)
    tmp = np.empty_like(lower)
    onehot = [b0 == o for o in range(N_ORI)]  # each mask serves two planes
    for o in range(N_ORI):
        np.multiply(lower, onehot[o], out=planes[o])
        np.multiply(upper, onehot[o - 1], out=tmp)
        planes[o] += tmp
    return planes


_TWO_PI = np.float32(2 * np.pi)
_BIN_SCALE = np.float32(N_ORI / (2 * np.pi))


@kernels.jit
def _shares_kernel(t, gx, gy, planes):
    """Compiled twin of ``orientation_planes``' numpy steps: write into ``planes`` (8, H, W), zeros, each
    pixel's two bilinear shares of its gradient magnitude (``t`` = ``np.arctan2(gy, gx)``, float32 H x W)."""
    zero, one = np.float32(0.0), np.float32(1.0)
    h, w = t.shape
    for i in range(h):
        for j in range(w):
            a, b = np.float64(gx[i, j]), np.float64(gy[i, j])
            mag = np.float32(np.sqrt(a * a + b * b))  # glibc's float hypot, as np.hypot
            v = t[i, j]
            if v < zero:
                v = v + _TWO_PI
            v = (v + zero) * _BIN_SCALE  # + 0 turns -0 into +0, as the numpy path
            f = np.floor(v)
            w1 = v - f
            b0 = np.int64(f)
            if b0 == N_ORI:
                b0 = 0
            planes[b0, i, j] = (one - w1) * mag
            planes[b0 + 1 if b0 + 1 < N_ORI else 0, i, j] = mag * w1


@kernels.jit
def _histograms_kernel(planes, ys, xs, bin_size, wprod, out):
    """out[i, (by * 4 + bx) * 8 + o] = planes[o, ys[i] + by * bin, xs[i] + bx * bin] * wprod[by, bx]."""
    n_ori, nbins = planes.shape[0], wprod.shape[0]
    for i in range(len(ys)):
        for by in range(nbins):
            y = ys[i] + by * bin_size
            for bx in range(nbins):
                x, wt, d = xs[i] + bx * bin_size, wprod[by, bx], (by * nbins + bx) * n_ori
                for o in range(n_ori):
                    out[i, d + o] = planes[o, y, x] * wt


def sift_histograms(planes: np.ndarray, ys: np.ndarray, xs: np.ndarray, bin_size: int, wprod: np.ndarray) -> np.ndarray:
    """(n, 128) raw dense SIFT histograms whose first bin sits at pixel (ys[i], xs[i]) of the filtered
    orientation ``planes`` (8, H, W), bin (by, bx) weighted by ``wprod[by, bx]`` (float32 4 x 4), in the
    descriptor layout (by, bx, orientation), by the compiled kernel: written in that order, no transpose."""
    out = np.empty((len(ys), wprod.size * planes.shape[0]), np.float32)
    _histograms_kernel(
        planes,
        np.asarray(ys, np.int64),
        np.asarray(xs, np.int64),
        int(bin_size),
        np.ascontiguousarray(wprod, np.float32),
        out,
    )
    return out


def triangular_kernel(bin_size: int) -> np.ndarray:
    r = np.arange(-(bin_size - 1), bin_size, dtype=np.float32)
    return 1.0 - np.abs(r) / bin_size


def grid_positions(length: int, bin_size: int, step: int) -> np.ndarray:
    """First-bin-centre coordinates of the descriptors along one axis."""
    last = length - 1 - (N_BINS - 1) * bin_size
    return np.arange(0, last + 1, step, dtype=np.int64) if last >= 0 else np.zeros(0, np.int64)


def bin_weights() -> np.ndarray:
    o = np.arange(N_BINS) - (N_BINS - 1) / 2
    return np.exp(-(o**2) / (2 * WINDOW_SIZE**2)).astype(np.float32)


def normalize_sift(
    raw: np.ndarray, contrast_threshold: float = 0.0, root: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """(..., 128) raw histograms -> (normalised descriptors, raw norms) (step 5)."""
    raw = np.asarray(raw, np.float32)
    norm = np.sqrt(np.einsum("...i,...i->...", raw, raw))  # float32 throughout, in place below
    d = raw * (1.0 / np.maximum(norm, 1e-12))[..., None]
    np.minimum(d, 0.2, out=d)
    d *= (1.0 / np.maximum(np.sqrt(np.einsum("...i,...i->...", d, d)), 1e-12))[..., None]
    if root:
        d *= (1.0 / (d.sum(-1) + 1e-12))[..., None]  # d >= 0: its L1 norm is its sum
        np.sqrt(d, out=d)
    d[norm < max(contrast_threshold, 1e-12)] = 0
    return d.astype(np.float32, copy=False), norm.astype(np.float32, copy=False)  # (already float32: no copy)


def descriptor_centres(shape: tuple[int, int], bin_size: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """(xs, ys) pixel centres of the descriptor grid ``dense_sift`` computes on an image of ``shape`` (h, w)."""
    half = (N_BINS - 1) / 2 * bin_size
    return grid_positions(shape[1], bin_size, step) + half, grid_positions(shape[0], bin_size, step) + half


def dense_sift(
    gray: np.ndarray,
    bin_size: int,
    step: int,
    smooth_sigma: float | None = None,
    contrast_threshold: float = 0.0,
    root: bool = True,
    contrast: str = "l2",
    where: np.ndarray | None = None,
) -> DenseDescriptors:
    """Dense (Root)SIFT of a float gray image (see the module docstring for the exact definition).

    ``where``: (ny, nx) bool, the descriptors wanted; the others come back 0 with norm 0 (the wanted ones are
    the same, bit for bit: DensePV compares only descriptors centred in the rendered mask)."""
    gray = np.asarray(gray, np.float32)
    if gray.ndim != 2:
        raise InLocError(f"dense_sift expects a 2-D gray image, got {gray.shape}")
    raw_planes = orientation_planes(gray, smooth_sigma)
    k = triangular_kernel(bin_size)
    planes = np.empty_like(raw_planes)  # filtered straight into one array: no temporary per plane
    for o in range(N_ORI):
        cv2.sepFilter2D(raw_planes[o], -1, k, k, dst=planes[o], borderType=cv2.BORDER_CONSTANT)
    del raw_planes
    x0 = grid_positions(gray.shape[1], bin_size, step)
    y0 = grid_positions(gray.shape[0], bin_size, step)
    ny, nx = len(y0), len(x0)
    w = bin_weights()
    if where is not None:
        if where.shape != (ny, nx):
            raise InLocError(f"dense_sift: where has shape {where.shape}, the grid is {(ny, nx)}")
        iy, ix = np.nonzero(where)
        sub = _dense_sift_at(planes, y0[iy], x0[ix], bin_size, w, contrast_threshold, root, contrast)
        desc = np.zeros((ny, nx, N_BINS * N_BINS * N_ORI), np.float32)
        norm = np.zeros((ny, nx), np.float32)
        desc[iy, ix], norm[iy, ix] = sub
        half = (N_BINS - 1) / 2 * bin_size
        return DenseDescriptors(desc, x0 + half, y0 + half, norm)
    if kernels.enabled() and ny and nx:  # the same products, written in the descriptor layout in one pass
        yy, xx = np.repeat(y0, nx), np.tile(x0, ny)
        raw = sift_histograms(planes, yy, xx, bin_size, w[:, None] * w[None, :]).reshape(ny, nx, -1)
        desc, norm = _normalize(raw, bin_size, contrast_threshold, root, contrast)
        half = (N_BINS - 1) / 2 * bin_size
        return DenseDescriptors(desc, x0 + half, y0 + half, norm)
    # bin (by, bx) of every descriptor sits on one strided sub-grid of the planes: 16 slices, no gather;
    # written plane-major (contiguous writes), then one transpose to (ny, nx, by, bx, o)
    raw = np.empty((N_BINS, N_BINS, N_ORI, ny, nx), np.float32)
    for by in range(N_BINS if ny and nx else 0):
        ys = slice(by * bin_size, by * bin_size + (ny - 1) * step + 1, step)
        for bx in range(N_BINS):
            xs = slice(bx * bin_size, bx * bin_size + (nx - 1) * step + 1, step)
            np.multiply(planes[:, ys, xs], w[by] * w[bx], out=raw[by, bx])
    raw = np.ascontiguousarray(raw.reshape(N_BINS * N_BINS * N_ORI, ny, nx).transpose(1, 2, 0))
    desc, norm = _normalize(raw, bin_size, contrast_threshold, root, contrast)
    half = (N_BINS - 1) / 2 * bin_size
    return DenseDescriptors(desc, x0 + half, y0 + half, norm)


def _normalize(
    raw: np.ndarray, bin_size: int, contrast_threshold: float, root: bool, contrast: str
) -> tuple[np.ndarray, np.ndarray]:
    """(descriptors, contrast norms) of raw (..., 128) histograms (step 5; the contrast measure)."""
    if contrast == "mass":  # VLFeat vl_dsift frame norm; zeroing is the same rule on another measure
        desc, _ = normalize_sift(raw, 0.0, root)
        norm = raw.sum(-1) / np.float32((N_BINS - 1) * bin_size + 1) ** 2
        desc[norm < max(contrast_threshold, 1e-12)] = 0
        return desc, norm
    if contrast == "l2":
        return normalize_sift(raw, contrast_threshold, root)
    raise InLocError(f"dense_sift: contrast must be 'l2' or 'mass', got {contrast!r}")


def _dense_sift_at(
    planes: np.ndarray,
    ys: np.ndarray,
    xs: np.ndarray,
    bin_size: int,
    w: np.ndarray,
    contrast_threshold: float,
    root: bool,
    contrast: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Descriptors whose first bin sits at pixel (ys[i], xs[i]) of the filtered ``planes``: the grid path's
    values (the same products, gathered instead of sliced)."""
    if kernels.enabled():
        raw = sift_histograms(planes, ys, xs, bin_size, w[:, None] * w[None, :])
        return _normalize(raw, bin_size, contrast_threshold, root, contrast)
    # as the grid path: written plane-major (flat ``take`` gathers, contiguous writes), then one transpose
    n, width = len(ys), planes.shape[2]
    flat = planes.reshape(N_ORI, -1)
    first = ys * width + xs
    raw = np.empty((N_BINS, N_BINS, N_ORI, n), np.float32)
    for by in range(N_BINS):
        for bx in range(N_BINS):
            np.multiply(flat.take(first + (by * width + bx) * bin_size, axis=1), w[by] * w[bx], out=raw[by, bx])
    raw = np.ascontiguousarray(raw.reshape(N_BINS * N_BINS * N_ORI, n).T)
    return _normalize(raw, bin_size, contrast_threshold, root, contrast)


SiftRequest = tuple[np.ndarray, int, int, float]  # (gray image, bin size, step, smoothing sigma)


class SiftMemo:
    """Dense RootSIFT of one image, computed once per (gray size, bin, step, smoothing): the DensePE fine
    grid and DenseVLAD's scale of the same bin size are the same call (``inloc.localizer.describe_image``).
    Use one memo per image only: the key does not look at the pixels."""

    def __init__(self) -> None:
        self._done: dict[tuple, DenseDescriptors] = {}

    @staticmethod
    def _key(gray: np.ndarray, bin_size: int, step: int, smooth_sigma: float) -> tuple:
        return gray.shape, int(bin_size), int(step), float(smooth_sigma)

    def rootsift(self, gray: np.ndarray, bin_size: int, step: int, smooth_sigma: float) -> DenseDescriptors:
        key = self._key(gray, bin_size, step, smooth_sigma)
        if key not in self._done:
            self._done[key] = dense_sift(gray, bin_size, step, smooth_sigma=smooth_sigma, root=True)
        return self._done[key]

    def prefetch(self, requests: Sequence[SiftRequest], threads: int) -> None:
        """Compute the distinct ``(gray, bin_size, step, smooth_sigma)`` requests not yet done on ``threads``
        threads (dense SIFT releases the GIL in numpy / OpenCV), so that later ``rootsift`` calls find them."""
        todo = {self._key(*r): r for r in requests}
        todo = [r for k, r in todo.items() if k not in self._done]
        for r, d in zip(
            todo, thread_map(lambda r: dense_sift(r[0], r[1], r[2], smooth_sigma=r[3], root=True), todo, threads)
        ):
            self._done[self._key(*r)] = d
