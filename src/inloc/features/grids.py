"""Coarse + fine dense feature grids for DensePE, behind one interface.

Two sources (``DenseFeatureConfig.kind``):
  * ``"rootsift"`` (default, training-free): dense RootSIFT (``inloc.features.dense_sift``) at a coarse
    and a fine scale of the image resized to a long side of ``cfg.max_side`` (small images upsampled
    too unless ``cfg.upsample`` is off: one relative grid for every image), each on the image blurred with
    sigma = bin * ``smooth_ratio``; a cell is invalid when its raw gradient energy per bin area
    (descriptor norm / bin^2) is below ``min_contrast``.
  * ``"vgg16"`` (paper): conv5_3 (pre-ReLU, stride 16) and ReLU(pool3(conv3_3)) (stride 8) of the
    NetVLAD VGG16, every cell L2-normalised; all-zero cells are invalid.

Cell centres are stored in ORIGINAL image pixels (pixel-centre convention of ``inloc.geometry``), so
matches feed PnP / XYZ lookup directly. With ``cfg.binarize`` both levels hold packed sign bits.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import h5py
import numpy as np

from ..config import DenseFeatureConfig
from ..errors import InLocError
from .binarize import binarize
from .dense_sift import SiftMemo, SiftRequest, to_gray


@dataclass
class DenseGrids:
    """Two regular grids of descriptors (row-major cells) of one image."""

    coarse: np.ndarray  # (Nc, D) float32 L2-normalised, or (Nc, D/8) packed uint8
    coarse_xy: np.ndarray  # (Nc, 2) float32 cell centres, original pixels
    coarse_shape: tuple[int, int]
    coarse_valid: np.ndarray  # (Nc,) bool: False = low contrast, never matched
    fine: np.ndarray
    fine_xy: np.ndarray
    fine_shape: tuple[int, int]
    fine_valid: np.ndarray
    image_size: tuple[int, int]  # (w, h) of the original image

    def __post_init__(self) -> None:
        self.coarse_shape = tuple(int(v) for v in self.coarse_shape)
        self.fine_shape = tuple(int(v) for v in self.fine_shape)
        self.image_size = tuple(int(v) for v in self.image_size)
        for lvl in ("coarse", "fine"):
            f, xy, v = getattr(self, lvl), getattr(self, f"{lvl}_xy"), getattr(self, f"{lvl}_valid")
            n = int(np.prod(getattr(self, f"{lvl}_shape")))
            if f.ndim != 2 or len(f) != n or xy.shape != (n, 2) or v.shape != (n,):
                raise InLocError(
                    f"DenseGrids: inconsistent {lvl} arrays {f.shape} {xy.shape} {v.shape} "
                    f"for grid {getattr(self, f'{lvl}_shape')}"
                )

    @property
    def binary(self) -> bool:
        return self.coarse.dtype == np.uint8

    def nbytes(self) -> int:
        """Memory of the stored arrays (what a database image costs)."""
        return sum(
            a.nbytes for a in (self.coarse, self.coarse_xy, self.coarse_valid, self.fine, self.fine_xy, self.fine_valid)
        )

    def axes(self, level: str) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(xs, ys, stride_x, stride_y) of a regular grid level, in original pixels."""
        gh, gw = getattr(self, f"{level}_shape")
        xy = getattr(self, f"{level}_xy").reshape(gh, gw, 2)
        xs, ys = xy[0, :, 0].astype(np.float64), xy[:, 0, 1].astype(np.float64)
        sx = xs[1] - xs[0] if gw > 1 else float(self.image_size[0])
        sy = ys[1] - ys[0] if gh > 1 else float(self.image_size[1])
        return xs, ys, float(sx), float(sy)


def working_size(width: int, height: int, max_side: int, upsample: bool = True) -> tuple[int, int]:
    """(w, h) after resizing so the long side is ``max_side`` (at most ``max_side`` if not ``upsample``)."""
    s = max_side / max(width, height)
    s = s if upsample else min(1.0, s)
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


def _resize(rgb: np.ndarray, cfg: DenseFeatureConfig) -> np.ndarray:
    h, w = rgb.shape[:2]
    ww, wh = working_size(w, h, cfg.max_side, cfg.upsample)
    if (ww, wh) == (w, h):
        return rgb
    return cv2.resize(rgb, (ww, wh), interpolation=cv2.INTER_AREA if ww < w else cv2.INTER_LINEAR)


def _to_original(xy_work: np.ndarray, work_size: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    s = np.array([size[0] / work_size[0], size[1] / work_size[1]])
    return ((xy_work + 0.5) * s - 0.5).astype(np.float32)


def _sift_level(
    gray: np.ndarray, bin_size: int, stride: int, cfg: DenseFeatureConfig, size: tuple[int, int], memo: SiftMemo
):
    d = memo.rootsift(gray, bin_size, stride, bin_size * cfg.smooth_ratio)
    gh, gw = d.grid_shape
    if gh == 0 or gw == 0:
        raise InLocError(f"image {gray.shape[1]}x{gray.shape[0]} too small for dense SIFT bin {bin_size}")
    desc = d.desc.reshape(gh * gw, -1)
    # upsampling by s divides gradients (per working pixel) by s: measure contrast per original pixel
    up = max(1.0, gray.shape[1] / size[0])
    valid = (d.norm.reshape(-1) * up / bin_size**2) >= cfg.min_contrast
    xy = _to_original(d.centres(), (gray.shape[1], gray.shape[0]), size)
    return desc, xy, (gh, gw), valid


def _finish(grids: DenseGrids, cfg: DenseFeatureConfig) -> DenseGrids:
    if cfg.binarize:
        grids.coarse = binarize(grids.coarse, cfg.binary_threshold)
        grids.fine = binarize(grids.fine, cfg.binary_threshold)
    return grids


def sift_requests(rgb: np.ndarray, cfg: DenseFeatureConfig) -> list[SiftRequest]:
    """The dense SIFT computations :func:`extract_grids` makes (for ``SiftMemo.prefetch``); none for CNN grids."""
    if cfg.kind != "rootsift":
        return []
    gray = to_gray(_resize(np.asarray(rgb), cfg))
    return [
        (gray, b, s, b * cfg.smooth_ratio)
        for b, s in ((cfg.coarse_bin, cfg.coarse_stride), (cfg.fine_bin, cfg.fine_stride))
    ]


def extract_grids(rgb: np.ndarray, cfg: DenseFeatureConfig, cnn=None, memo: SiftMemo | None = None) -> DenseGrids:
    """Coarse + fine grids of an HxWx3 uint8 RGB image (see the module docstring). ``memo`` shares dense
    SIFT computations with other users of the same image (DenseVLAD)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.size == 0:
        raise InLocError(f"extract_grids expects an HxWx3 RGB image, got shape {rgb.shape}")
    size = (rgb.shape[1], rgb.shape[0])
    work = _resize(rgb, cfg)
    if cfg.kind == "rootsift":
        gray = to_gray(work)
        memo = memo or SiftMemo()
        c = _sift_level(gray, cfg.coarse_bin, cfg.coarse_stride, cfg, size, memo)
        f = _sift_level(gray, cfg.fine_bin, cfg.fine_stride, cfg, size, memo)
        return _finish(DenseGrids(*c, *f, image_size=size), cfg)
    if cnn is None:  # "vgg16" (choices checked by the config)
        raise InLocError("dense features 'vgg16' need the VGG16 network (cnn=...)")
    maps = cnn.forward_all(work)
    return grids_from_cnn_maps(maps["conv3"], maps["conv5"], size, cfg)


def _map_level(fmap, size: tuple[int, int]):
    a = fmap.detach().cpu().numpy() if hasattr(fmap, "detach") else np.asarray(fmap)
    a = np.asarray(a, np.float32)
    if a.ndim == 4 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 3:
        raise InLocError(f"CNN feature map must be (C,H,W) or (1,C,H,W), got shape {a.shape}")
    C, h, w = a.shape
    desc = a.reshape(C, h * w).T
    norm = np.linalg.norm(desc, axis=1)
    valid = norm > 1e-6
    desc = desc / np.maximum(norm, 1e-12)[:, None]
    # cell i covers [i, i+1) * (W / w) original pixels: centre in the pixel-centre convention
    gx = (np.arange(w) + 0.5) * (size[0] / w) - 0.5
    gy = (np.arange(h) + 0.5) * (size[1] / h) - 0.5
    X, Y = np.meshgrid(gx, gy)
    xy = np.stack([X.ravel(), Y.ravel()], axis=1).astype(np.float32)
    return np.ascontiguousarray(desc, np.float32), xy, (h, w), valid


def grids_from_cnn_maps(conv3, conv5, image_size: tuple[int, int], cfg: DenseFeatureConfig | None = None) -> DenseGrids:
    """Grids from precomputed VGG16 maps (C,H,W): conv5 coarse, conv3 fine; ``image_size`` = (w, h)."""
    size = (int(image_size[0]), int(image_size[1]))
    g = DenseGrids(*_map_level(conv5, size), *_map_level(conv3, size), image_size=size)
    return _finish(g, cfg) if cfg is not None else g


_ARRAYS = ("coarse", "coarse_xy", "coarse_valid", "fine", "fine_xy", "fine_valid")


def for_storage(grids: DenseGrids, dtype: str) -> DenseGrids:
    """The grids as written to a database store (``DenseFeatureConfig.storage_dtype``): float descriptors
    as float16 or float32; binary (packed uint8) ones unchanged."""
    if dtype not in ("float16", "float32"):
        raise InLocError(f"dense.storage_dtype must be 'float16' or 'float32', got {dtype!r}")
    if grids.binary:
        return grids
    return dataclasses.replace(grids, coarse=grids.coarse.astype(dtype), fine=grids.fine.astype(dtype))


def write_grids(group, grids: DenseGrids) -> None:
    """Store grids in an h5py group (datasets + shape attributes); overwrites existing entries."""
    for name in _ARRAYS:
        if name in group:
            del group[name]
        group.create_dataset(name, data=getattr(grids, name))
    group.attrs["coarse_shape"] = np.asarray(grids.coarse_shape, np.int64)
    group.attrs["fine_shape"] = np.asarray(grids.fine_shape, np.int64)
    group.attrs["image_size"] = np.asarray(grids.image_size, np.int64)


def _read_whole(obj) -> np.ndarray:
    """A whole dataset or attribute (low-level h5py id) into a new array."""
    a = np.empty(obj.shape, obj.dtype)
    if a.size:
        if isinstance(obj, h5py.h5d.DatasetID):
            obj.read(h5py.h5s.ALL, h5py.h5s.ALL, a)
        else:
            obj.read(a)
    return a


def read_grids(group, coarse_only: bool = False, fine_float16: bool = False) -> DenseGrids:
    """Inverse of :func:`write_grids`. ``coarse_only`` skips reading the (large) fine level: the
    result has an empty fine grid (re-ranking many candidates needs only the coarse one).
    ``fine_float16``: a float16-stored fine level stays float16 (for ``match_coarse_to_fine``, which
    converts only the cells its windows compare: converting a whole 640x480 fine grid costs more than
    reading it).

    Read through h5py's low-level API: a query reads hundreds of grids, and the high-level objects cost
    ~1 ms per coarse grid (3 small datasets + 3 attributes) against ~0.3 ms this way."""
    gid = group.id
    try:
        ds = {n: h5py.h5d.open(gid, n.encode()) for n in _ARRAYS}
        shapes = {
            k: tuple(int(v) for v in _read_whole(h5py.h5a.open(gid, k.encode())))
            for k in ("coarse_shape", "fine_shape", "image_size")
        }
    except KeyError:
        missing = [n for n in _ARRAYS if n not in group]
        raise InLocError(
            f"dense grids incomplete (missing {missing or ['attributes']})", f"{group.file.filename}:{group.name}"
        ) from None
    names = _ARRAYS[:3] if coarse_only else _ARRAYS
    return grids_from_arrays(
        {n: _read_whole(ds[n]) for n in names}, shapes, ds["fine"].shape[1], ds["fine"].dtype, coarse_only, fine_float16
    )


def grids_from_arrays(
    a: dict[str, np.ndarray],
    shapes: dict[str, tuple[int, ...]],
    fine_dim: int,
    fine_dtype,
    coarse_only: bool = False,
    fine_float16: bool = False,
) -> DenseGrids:
    """:func:`read_grids`' result from the stored arrays (``_ARRAYS``; without the fine ones when
    ``coarse_only``) and shape attributes, however they were read (``Store`` maps contiguous datasets)."""
    a = dict(a)
    for n in ("coarse",) if fine_float16 else ("coarse", "fine"):  # float16 storage (``for_storage``):
        if n in a and a[n].dtype == np.float16:  # matching works in float32
            a[n] = a[n].astype(np.float32)  # exact
    if coarse_only:
        a.update(
            fine=np.zeros((0, fine_dim), fine_dtype), fine_xy=np.zeros((0, 2), np.float32), fine_valid=np.zeros(0, bool)
        )
    return DenseGrids(
        a["coarse"],
        a["coarse_xy"],
        shapes["coarse_shape"],
        a["coarse_valid"],
        a["fine"],
        a["fine_xy"],
        (0, 0) if coarse_only else shapes["fine_shape"],
        a["fine_valid"],
        shapes["image_size"],
    )
