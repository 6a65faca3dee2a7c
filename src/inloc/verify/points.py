"""Which coloured points DensePV renders for a candidate pose (config ``pv.point_source``).

"scan" (paper): the point cloud of the scan the candidate database image was cut from. "nearby": that scan
fused with the other scans of the same floor whose views centre within ``pv.nearby_radius_m`` of the
candidate pose (closest first, at most ``pv.max_scans``) - for RGB-D frames, where one frame sees little of
the query. Above ``pv.max_points`` the fused cloud is subsampled, each scan contributing in proportion to
its size.

Each scan is shuffled once (fixed seed; ``shuffled``), so a subsample is a prefix of every part: no
per-candidate random choice over tens of millions of points (that alone cost more than the rendering).
``build_database`` stores the shuffled points of every scan (capped at ``pv.max_points``) in the database;
``ScanCache`` memory-maps those and falls back to loading (and shuffling) from the dataset.

Frustum culling (``pv.cull_grid`` = G > 0): each scan's points are binned once on a G x G x G grid over their
bounding box (``bin_points``); per candidate only the points of cells whose box meets the render camera's
frustum (widened by ``CULL_MARGIN_PX``) are handed to the renderer, in their stored order. A culled point
projects outside the image or behind the camera, where the renderer drops it anyway: the rendering is the same,
bit for bit. A query camera sees a small part of a panorama (7 % of its points in the demo building), so this
removes most of DensePV's per-point work.
"""

from __future__ import annotations

import threading
import warnings
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .. import kernels
from ..config import PVConfig
from ..datasets.model import DatabaseImage, Dataset, Scan
from ..errors import InLocError
from ..geometry import Camera, Pose

Points = tuple[np.ndarray, np.ndarray]  # (N,3) float32 world xyz, (N,3) uint8 rgb
EMPTY: Points = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))
CULL_MARGIN_PX = 2.0  # the culling frustum is this much wider than the image (float32 projection vs float64 test)
NEAR_M = 1e-3  # the renderer drops points nearer than this (``render.NEAR``)
CULL_MAX_FRACTION = 0.5  # above this visible fraction a part is rendered whole (gather ~ render cost a point)
SORT_BELOW_FRACTION = 40  # culled points are sorted back into stored order when fewer than 1/40 of the scan's,
# else marked in a mask of the scan (measured crossover: ~1/50 at 2M points)


def check_scans(dataset: Dataset, cfg: PVConfig) -> list[str]:
    """The database scans DensePV has no point cloud for. With DensePV on they are an InLocError naming
    the (first) missing file, unless ``cfg.missing_scans == "skip"``: then a warning, and those
    candidates score 0. Called by ``build_database`` before any feature is computed."""
    if cfg.missing_scans not in ("error", "skip"):
        raise InLocError(f"pv.missing_scans must be 'error' or 'skip', got {cfg.missing_scans!r}")
    needed = dict.fromkeys(d.scan for d in dataset.database if d.scan)
    absent = [s for s in needed if s not in dataset.scans]
    if not cfg.enabled:
        return absent
    for s in needed:  # unreadable files fail now, not after the features (sources may offer a cheap check)
        check = getattr(dataset.scans[s].points, "check", None) if s in dataset.scans else None
        if check is not None:
            check()
    if not absent:
        return absent
    where = dataset.missing_scans.get(absent[0])
    msg = (
        f"{len(absent)} of {len(needed)} scans have no point cloud for DensePV (first: {absent[0]!r}"
        + (f", expected at {where}" if where else "")
        + ")"
    )
    if cfg.missing_scans == "error":
        raise InLocError(
            msg + "; set pv.missing_scans=skip to build without them (their candidates then "
            "score 0 in DensePV) or pv.enabled=false"
        )
    warnings.warn(
        f"{msg}: building WITHOUT their DensePV points; their candidates will score 0 (pv.missing_scans = 'skip')",
        stacklevel=2,
    )
    return absent


def scan_centres(db: Sequence[DatabaseImage]) -> dict[str, tuple[str, np.ndarray]]:
    """scan -> (floor, mean camera centre of its database views)."""
    acc: dict[str, list[np.ndarray]] = {}
    floor: dict[str, str] = {}
    for d in db:
        if d.scan is not None:
            acc.setdefault(d.scan, []).append(d.pose.center)
            floor[d.scan] = d.floor
    return {s: (floor[s], np.mean(c, axis=0)) for s, c in acc.items()}


def select_scans(
    db_image: DatabaseImage, pose: Pose | None, centres: Mapping[str, tuple[str, np.ndarray]], cfg: PVConfig
) -> list[str]:
    """The scans whose points are rendered for a candidate (its own first)."""
    scans = [db_image.scan] if db_image.scan else []
    if cfg.point_source == "nearby" and pose is not None:
        c = pose.center
        near = sorted(
            (float(np.linalg.norm(cen - c)), s)
            for s, (fl, cen) in centres.items()
            if fl == db_image.floor and s != db_image.scan
        )
        scans += [s for dist, s in near if dist <= cfg.nearby_radius_m][: max(0, cfg.max_scans - len(scans))]
    return scans


def subsample_sizes(sizes: Sequence[int], max_points: int) -> np.ndarray:
    """How many points of each part the fused cloud keeps: all, or a proportional share of ``max_points``."""
    sizes = np.asarray(sizes, np.int64)
    total = int(sizes.sum())
    return sizes if total <= max_points else np.floor(sizes * (max_points / total)).astype(np.int64)


def fuse(parts: Sequence[Points], max_points: int) -> Points:
    """Concatenate shuffled point sets, keeping at most ``max_points`` (a proportional prefix of each)."""
    if not parts:
        return EMPTY
    take = subsample_sizes([len(p[0]) for p in parts], max_points)
    xyz = np.concatenate([p[0][:k] for p, k in zip(parts, take)])
    rgb = np.concatenate([p[1][:k] for p, k in zip(parts, take)])
    return xyz, rgb


def shuffled(xyz: np.ndarray, rgb: np.ndarray, cap: int | None = None, seed: int = 0) -> Points:
    """The points in a fixed random order (at most ``cap`` of them), contiguous float32 / uint8."""
    perm = np.random.default_rng(seed).permutation(len(xyz))[:cap]
    return np.ascontiguousarray(xyz[perm], np.float32), np.ascontiguousarray(rgb[perm], np.uint8)


@dataclass(frozen=True)
class Cells:
    """A scan's points grouped by the cell of a grid over their bounding box, for frustum culling (see the
    module docstring). Non-finite points sit in the extra cell ``n_cells``, which is never visible."""

    order: np.ndarray  # (N,) int32 stored positions of the points, grouped by cell (ascending within one)
    start: np.ndarray  # (n_cells + 2,) where each cell's group starts in ``order`` (N at the end)
    lo: np.ndarray  # (3,) float64 grid origin (the points' minimum)
    size: np.ndarray  # (3,) float64 cell size per axis
    occupied: np.ndarray  # (M,) the non-empty cells
    grid: int

    @property
    def n_cells(self) -> int:
        return self.grid**3

    def arrays(self) -> dict[str, np.ndarray]:
        """For storage (``Store.write_cells``); ``Cells.from_arrays`` inverts it."""
        return {
            "order": self.order,
            "start": self.start,
            "lo": self.lo,
            "size": self.size,
            "occupied": self.occupied,
            "grid": np.array(self.grid),
        }

    @classmethod
    def from_arrays(cls, a: Mapping[str, np.ndarray]) -> "Cells":
        return cls(a["order"], a["start"], a["lo"], a["size"], a["occupied"], int(a["grid"]))


def bin_points(xyz: np.ndarray, grid: int) -> Cells:
    """The cells of a ``grid``^3 binning of ``xyz``'s bounding box."""
    if not 1 <= grid <= 40:  # uint16 cell ids
        raise InLocError(f"pv.cull_grid must be in 1..40 (or 0 = off), got {grid}")
    xt = np.ascontiguousarray(np.asarray(xyz, np.float32).T)  # (3, N): per-axis passes over contiguous rows
    ok = np.isfinite(xt[0]) & np.isfinite(xt[1]) & np.isfinite(xt[2])
    every = bool(ok.all())
    lo, size = np.zeros(3), np.ones(3)
    cell = np.zeros(len(ok), np.uint16)
    for a in range(3):
        v = xt[a] if every else xt[a][ok]
        if v.size:
            lo[a] = float(v.min())
            size[a] = max((float(v.max()) - lo[a]) / grid, 1e-6)
        i = xt[a] - np.float32(lo[a])
        i *= np.float32(1 / size[a])
        np.floor(i, out=i)
        np.clip(i, 0, grid - 1, out=i)
        cell *= grid
        cell += np.nan_to_num(i, nan=0.0).astype(np.uint16)
    cell[~ok] = grid**3
    counts = np.bincount(cell, minlength=grid**3 + 1)
    return Cells(
        np.argsort(cell, kind="stable").astype(np.int32),
        np.concatenate([[0], np.cumsum(counts)]),
        lo,
        size,
        np.flatnonzero(counts[:-1]),
        grid,
    )


@kernels.jit
def _cells_kernel(order, first, last, k, xyz, rgb, hit):
    """Compiled twin of ``culled``'s numpy path: the points of the cells ``first[c]:last[c]`` (ranges of
    ``order``) among the first ``k``, in their stored order: a mark per point, then one scan of the marks
    that copies and clears them."""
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


_local = threading.local()


def _cells_in_order(
    order: np.ndarray, first: np.ndarray, last: np.ndarray, k: int, xyz: np.ndarray, rgb: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(xyz, rgb) of the points at positions ``order[first[c]:last[c]]`` (every c) that are below ``k``, in
    ascending position, by the compiled kernel: ``xyz`` (N, 3) float32 and ``rgb`` (N, 3) uint8, C-contiguous."""
    hit = getattr(_local, "hit", None)
    if hit is None or len(hit) != len(order):  # all False between calls (the kernel clears its marks)
        hit = _local.hit = np.zeros(len(order), np.bool_)
    try:
        return _cells_kernel(order, first, last, k, xyz, rgb, hit)
    except BaseException:  # (e.g. no memory for the output): marks may be left, start from a clean array
        _local.hit = None
        raise


def culled(points: Points, cells: Cells, visible: np.ndarray, k: int) -> Points:
    """The points of the ``visible`` cells among the first ``k`` of ``points`` (their stored order), in
    that order: exactly what the renderer would keep of the prefix, ties between equal depths included.
    When most points are visible (RGB-D frames near the candidate's view), gathering them costs more than
    rendering the rest: then the prefix itself (the renderer drops the others, the same rendering)."""
    a, b = cells.start[visible], cells.start[visible + 1]
    lens = b - a
    if lens.sum() > CULL_MAX_FRACTION * len(cells.order):
        return points[0][:k], points[1][:k]
    xyz, rgb = points
    if (
        kernels.enabled()
        and len(xyz) == len(cells.order)
        and xyz.dtype == np.float32
        and rgb.dtype == np.uint8
        and xyz.flags.c_contiguous
        and rgb.flags.c_contiguous
    ):  # the same points, one compiled pass
        return _cells_in_order(cells.order, a, b, k, xyz, rgb)
    # positions a_i .. b_i - 1 of every visible cell's group, concatenated
    pos = np.arange(int(lens.sum())) + np.repeat(a - np.concatenate([[0], np.cumsum(lens)[:-1]]), lens)
    sel = cells.order[pos]
    if len(sel) * SORT_BELOW_FRACTION < len(cells.order):
        if k < len(cells.order):
            sel = sel[sel < k]
        sel.sort()
    else:  # the stored order of many points: a scatter into a mask and its scan beat sorting them (same positions)
        hit = np.zeros(len(cells.order), bool)
        hit[sel] = True
        sel = np.flatnonzero(hit[:k])
    return np.asarray(points[0]).take(sel, axis=0), np.asarray(points[1]).take(sel, axis=0)


def visible_cells(cells: Cells, pose: Pose, camera: Camera, margin_px: float = CULL_MARGIN_PX) -> np.ndarray:
    """The cells whose box is not entirely outside one plane of the camera's frustum.

    The frustum: z >= NEAR and u, v within the image widened by ``margin_px``; in camera coordinates the side
    planes pass through the centre (u >= u0 <=> fx x + (cx - u0) z >= 0), mapped to world planes by the pose.
    A box is outside a plane when its corner farthest along the plane's normal is. Returns the visible
    cells' ids (ascending)."""
    K = camera.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u0, u1 = -0.5 - margin_px, camera.width - 0.5 + margin_px
    v0, v1 = -0.5 - margin_px, camera.height - 0.5 + margin_px
    n_cam = np.array([[fx, 0, cx - u0], [-fx, 0, u1 - cx], [0, fy, cy - v0], [0, -fy, v1 - cy], [0, 0, 1.0]])
    d_cam = np.array([0, 0, 0, 0, -NEAR_M])
    R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
    n_w = n_cam @ R  # (R^T n)^T: the planes' world normals, rows
    d_w = n_cam @ t + d_cam
    g = cells.grid
    occ = cells.occupied
    ijk = np.stack([occ // (g * g), (occ // g) % g, occ % g], axis=1)
    # a little wider than the cell: the points were binned in float32
    half = cells.size * (0.5 + 1e-3) + 1e-6 * (1 + np.abs(cells.lo) + cells.size * g)
    centre = cells.lo + (ijk + 0.5) * cells.size
    reach = centre @ n_w.T + np.abs(n_w) @ half + d_w  # (M, 5) largest value over each box
    return occ[(reach >= 0).all(axis=1)]


class ScanCache:
    """Thread-safe LRU of loaded scan point clouds, each shuffled once (see the module docstring)."""

    def __init__(
        self,
        scans: Mapping[str, Scan],
        capacity: int,
        seed: int = 0,
        stored: Callable[[str], Points | None] | None = None,
        allow_missing: bool = False,
        cells_mb: float = 512,
        stored_cells: Callable[[str], Mapping | None] | None = None,
    ) -> None:
        self.scans, self.capacity, self.seed, self.stored = scans, max(1, capacity), seed, stored
        self.stored_cells = stored_cells  # cells the build stored (else binned here)
        self.cells_bytes = int(cells_mb * 2**20)  # binned scans kept: binning costs ~80 ns a point, so keep
        self._cells_used = 0  # them longer than the (memory-mapped, cheap) points
        self.allow_missing = allow_missing  # a scan without points yields none (pv.missing_scans = "skip")
        self._cache: OrderedDict[str, Points] = OrderedDict()
        self._cells: OrderedDict[tuple[str, int], Cells] = OrderedDict()  # own LRU, bounded in bytes
        self._lock = threading.Lock()

    def get(self, name: str) -> Points:
        with self._lock:  # DensePV asks from several threads; one load per scan
            return self._get(name)

    def cells(self, name: str, grid: int) -> Cells:
        """The scan's points binned for culling (computed once per cached scan)."""
        with self._lock:
            pts = self._get(name)
            key = (name, grid)
            if key in self._cells:
                self._cells.move_to_end(key)
            else:
                a = self.stored_cells(name) if self.stored_cells is not None else None
                c = Cells.from_arrays(a) if a is not None else None
                ok = c is not None and c.grid == grid and len(c.order) == len(pts[0])
                self._cells[key] = c if ok else bin_points(pts[0], grid)
                self._cells_used += self._cells[key].order.nbytes
                while self._cells_used > self.cells_bytes and len(self._cells) > 1:
                    self._cells_used -= self._cells.popitem(last=False)[1].order.nbytes
            return self._cells[key]

    def _get(self, name: str) -> Points:
        if name in self._cache:
            self._cache.move_to_end(name)
            return self._cache[name]
        pts = self.stored(name) if self.stored is not None else None
        if pts is None:
            if name not in self.scans:
                if self.allow_missing:
                    return EMPTY
                raise InLocError(f"scan {name!r} has no point cloud in the dataset (DensePV needs it)")
            pts = shuffled(*self.scans[name].load(), seed=self.seed)
        self._cache[name] = pts
        while len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return pts


class CandidatePoints:
    """``points(db_image, pose)``: the coloured points DensePV renders for a candidate."""

    def __init__(
        self,
        scans: Mapping[str, Scan],
        db: Sequence[DatabaseImage],
        cfg: PVConfig,
        stored: Callable[[str], Points | None] | None = None,
        stored_cells: Callable[[str], Mapping | None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.centres = scan_centres(db)
        self.cache = ScanCache(
            scans,
            cfg.cache_scans,
            stored=stored,
            allow_missing=cfg.missing_scans == "skip",
            cells_mb=cfg.cull_cache_mb,
            stored_cells=stored_cells,
        )

    def __call__(self, db_image: DatabaseImage, pose: Pose | None, camera: Camera | None = None) -> Points:
        """With ``camera`` (the render camera) and ``pv.cull_grid`` > 0: only the points that can project
        into its image from ``pose`` (the same rendering, see the module docstring)."""
        names = select_scans(db_image, pose, self.centres, self.cfg)
        if camera is None or pose is None or self.cfg.cull_grid <= 0:
            return fuse([self.cache.get(s) for s in names], self.cfg.max_points)
        if not names:
            return EMPTY
        pts = [self.cache.get(s) for s in names]
        cells = [self.cache.cells(s, self.cfg.cull_grid) for s in names]
        take = subsample_sizes([len(p[0]) for p in pts], self.cfg.max_points)  # the same subsample as fuse
        margin = CULL_MARGIN_PX + self.cfg.splat  # a splat reaches splat // 2 pixels beyond its point
        parts = [culled(p, c, visible_cells(c, pose, camera, margin), int(k)) for p, c, k in zip(pts, cells, take)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
