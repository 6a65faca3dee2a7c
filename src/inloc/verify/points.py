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
"""
from __future__ import annotations

import threading
import warnings
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from ..config import PVConfig
from ..datasets.model import Dataset, DatabaseImage, Scan
from ..errors import InLocError
from ..geometry import Pose

Points = tuple[np.ndarray, np.ndarray]  # (N,3) float32 world xyz, (N,3) uint8 rgb
EMPTY: Points = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))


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
    msg = (f"{len(absent)} of {len(needed)} scans have no point cloud for DensePV (first: {absent[0]!r}"
           + (f", expected at {where}" if where else "") + ")")
    if cfg.missing_scans == "error":
        raise InLocError(msg + "; set pv.missing_scans=skip to build without them (their candidates then "
                         "score 0 in DensePV) or pv.enabled=false")
    warnings.warn(f"{msg}: building WITHOUT their DensePV points; their candidates will score 0 "
                  "(pv.missing_scans = 'skip')", stacklevel=2)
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


def select_scans(db_image: DatabaseImage, pose: Pose | None, centres: Mapping[str, tuple[str, np.ndarray]],
                 cfg: PVConfig) -> list[str]:
    """The scans whose points are rendered for a candidate (its own first)."""
    scans = [db_image.scan] if db_image.scan else []
    if cfg.point_source == "nearby" and pose is not None:
        c = pose.center
        near = sorted((float(np.linalg.norm(cen - c)), s) for s, (fl, cen) in centres.items()
                      if fl == db_image.floor and s != db_image.scan)
        scans += [s for dist, s in near if dist <= cfg.nearby_radius_m][: max(0, cfg.max_scans - len(scans))]
    elif cfg.point_source not in ("scan", "nearby"):
        raise InLocError(f"pv.point_source must be 'scan' or 'nearby', got {cfg.point_source!r}")
    return scans


def fuse(parts: Sequence[Points], max_points: int) -> Points:
    """Concatenate shuffled point sets, keeping at most ``max_points`` (a proportional prefix of each)."""
    if not parts:
        return EMPTY
    sizes = np.array([len(p[0]) for p in parts])
    total = int(sizes.sum())
    take = sizes if total <= max_points else np.floor(sizes * (max_points / total)).astype(int)
    xyz = np.concatenate([p[0][:k] for p, k in zip(parts, take)])
    rgb = np.concatenate([p[1][:k] for p, k in zip(parts, take)])
    return xyz, rgb


def shuffled(xyz: np.ndarray, rgb: np.ndarray, cap: int | None = None, seed: int = 0) -> Points:
    """The points in a fixed random order (at most ``cap`` of them), contiguous float32 / uint8."""
    perm = np.random.default_rng(seed).permutation(len(xyz))[:cap]
    return np.ascontiguousarray(xyz[perm], np.float32), np.ascontiguousarray(rgb[perm], np.uint8)


class ScanCache:
    """Thread-safe LRU of loaded scan point clouds, each shuffled once (see the module docstring)."""

    def __init__(self, scans: Mapping[str, Scan], capacity: int, seed: int = 0,
                 stored: Callable[[str], Points | None] | None = None, allow_missing: bool = False) -> None:
        self.scans, self.capacity, self.seed, self.stored = scans, max(1, capacity), seed, stored
        self.allow_missing = allow_missing  # a scan without points yields none (pv.missing_scans = "skip")
        self._cache: OrderedDict[str, Points] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, name: str) -> Points:
        with self._lock:  # DensePV asks from several threads; one load per scan
            return self._get(name)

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

    def __init__(self, scans: Mapping[str, Scan], db: Sequence[DatabaseImage], cfg: PVConfig,
                 stored: Callable[[str], Points | None] | None = None) -> None:
        self.cfg = cfg
        self.centres = scan_centres(db)
        self.cache = ScanCache(scans, cfg.cache_scans, stored=stored, allow_missing=cfg.missing_scans == "skip")

    def __call__(self, db_image: DatabaseImage, pose: Pose | None) -> Points:
        names = select_scans(db_image, pose, self.centres, self.cfg)
        return fuse([self.cache.get(s) for s in names], self.cfg.max_points)
