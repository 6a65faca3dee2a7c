"""DensePV (paper sec. 4.3): score a candidate pose by comparing the query with a rendering of the map.

Per candidate (exactly the authors' code, see shared/reference/inloc-parameters.md):
  1. render the scan's coloured points from the candidate pose with the query camera at the render scale
     (``render.render_scale``: 1/8 for 4032x3024 queries, ~504x378 pixels for smaller ones, never > 1);
  2. query and rendering to grayscale, each normalised by the mean and std of its pixels inside the
     rendering's mask; pixels outside the mask set to 0;
  3. DenseRootSIFT on both (bin 8 px, step 4 px, Gaussian smoothing 8/6, fast mode, descriptors whose
     VLFeat contrast ("mass", see ``inloc.features.dense_sift``) is below 0.005 zeroed);
  4. score = 1 / median over descriptors whose centre lies in the mask of ||d_query - d_render||_2;
     0 for a failed pose, an empty mask or no descriptor centre in the mask.
The candidate with the highest score is the answer (``select_best``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..config import PVConfig
from ..errors import InLocError
from ..features.dense_sift import DenseDescriptors, dense_sift, descriptor_centres, to_gray
from ..geometry import Camera, Pose, pose_error
from ..threads import thread_map
from .points import Points
from .render import Rendering, fill_holes, render_camera, render_points


@dataclass(frozen=True)
class PVResult:
    score: float  # 1 / median descriptor distance; 0 when the candidate cannot be scored
    median_dist: float  # NaN when no descriptor was compared
    n_desc: int  # descriptors compared (centre inside the mask)
    mask_fraction: float  # fraction of rendered pixels
    error_map: np.ndarray  # (ny, nx) per-descriptor L2 distance, NaN outside the mask
    reason: str | None = None  # why the score is 0 ("no pose", "empty mask", ...), else None
    xs: np.ndarray = field(default_factory=lambda: np.zeros(0))  # descriptor centres (render pixels)
    ys: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def ok(self) -> bool:
        return self.reason is None


def failed(reason: str, mask_fraction: float = 0.0) -> PVResult:
    return PVResult(0.0, float("nan"), 0, mask_fraction, np.zeros((0, 0), np.float32), reason)


def normalize_masked(gray: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(gray - mean) / std over the masked pixels; 0 outside the mask (and everywhere if it is empty)."""
    g = np.asarray(gray, np.float32)
    vals = g[mask]
    if vals.size == 0:
        return np.zeros_like(g)
    sd = float(vals.std())
    out = (g - float(vals.mean())) / (sd if sd > 1e-12 else 1.0)  # flat image: keep it flat, no NaN
    out[~mask] = 0
    return out


SPARSE_BELOW = 0.6  # descriptors wanted below this fraction of the grid: computed where needed (gathering
# them costs more than the strided grid pass above it; measured at 504x378)


def pv_descriptors(gray_norm: np.ndarray, cfg: PVConfig, mask: np.ndarray | None = None) -> DenseDescriptors:
    """DenseRootSIFT with DensePV's parameters; with ``mask``, only the descriptors ``compare`` uses (centred
    in the mask) are computed when they are few (the same values; the others are 0)."""
    where = None
    if mask is not None:
        xs, ys = descriptor_centres(gray_norm.shape, cfg.sift_bin, cfg.sift_step)
        inside = mask[np.rint(ys).astype(np.int64)[:, None], np.rint(xs).astype(np.int64)[None, :]]
        where = inside if inside.mean() < SPARSE_BELOW else None
    return dense_sift(
        gray_norm,
        cfg.sift_bin,
        cfg.sift_step,
        cfg.sift_smooth,
        cfg.contrast_threshold,
        root=True,
        contrast="mass",
        where=where,
    )  # VLFeat's dsift norm, as vl_phow in the paper


def _resize_to(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    if rgb.shape[1] == width and rgb.shape[0] == height:
        return rgb
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)


def compare(dq: DenseDescriptors, dr: DenseDescriptors, mask: np.ndarray) -> PVResult:
    """Score from query and rendering descriptors on the same grid (step 4 of the module docstring)."""
    frac = float(mask.mean()) if mask.size else 0.0
    if dq.desc.shape != dr.desc.shape:
        raise InLocError(f"DensePV: descriptor grids differ {dq.desc.shape} vs {dr.desc.shape}")
    iy, ix = np.rint(dr.ys).astype(np.int64), np.rint(dr.xs).astype(np.int64)
    inside = mask[iy[:, None], ix[None, :]]
    err = np.full(inside.shape, np.nan, np.float32)  # distances only where they count (the same values:
    err[inside] = np.linalg.norm(dq.desc[inside] - dr.desc[inside], axis=-1)  # each row is its own sum)
    n = int(inside.sum())
    if n == 0:
        return PVResult(0.0, float("nan"), 0, frac, err, "no descriptor centre in the mask", dr.xs, dr.ys)
    med = float(np.median(err[inside]))
    score = 1.0 / max(med, 1e-12)  # identical images: huge but finite
    return PVResult(score, med, n, frac, err, None, dr.xs, dr.ys)


def _prepare(rendering: Rendering, cfg: PVConfig) -> Rendering | PVResult:
    if cfg.fill_holes:
        rendering = fill_holes(rendering, max(3, 2 * cfg.splat + 1))
    frac = rendering.mask_fraction
    if not rendering.mask.any():
        return failed("empty mask (no point projects into the image)", 0.0)
    if frac < cfg.min_mask_fraction:
        return failed(f"mask fraction {frac:.4f} below pv.min_mask_fraction", frac)
    return rendering


def _score_gray(query_gray: np.ndarray, rendering: Rendering, cfg: PVConfig) -> PVResult:
    prep = _prepare(rendering, cfg)
    if isinstance(prep, PVResult):
        return prep
    mask = prep.mask
    dr = pv_descriptors(normalize_masked(to_gray(prep.rgb), mask), cfg, mask)
    dq = pv_descriptors(normalize_masked(query_gray, mask), cfg, mask)  # the query normalised per mask (paper)
    return compare(dq, dr, mask)


def pv_score(query_rgb: np.ndarray, rendering: Rendering, cfg: PVConfig) -> PVResult:
    """DensePV score of one rendering against the query (resized to the rendering's size if needed)."""
    q = np.asarray(query_rgb)
    if q.ndim != 3 or q.shape[2] != 3:
        raise InLocError(f"DensePV: query image must be HxWx3 RGB, got shape {q.shape}")
    h, w = rendering.mask.shape
    return _score_gray(to_gray(_resize_to(q, w, h)), rendering, cfg)


def verify_candidates(
    query_rgb: np.ndarray,
    query_camera: Camera,
    poses: Sequence[Pose | None],
    points: Sequence[Points] | Callable[[int], Points],
    cfg: PVConfig,
    threads: int = 1,
) -> list[PVResult]:
    """DensePV scores of candidate poses (one result per pose, ``None`` pose -> score 0, reason "no pose").

    ``points[i]`` (or ``points(i)``, called only for candidates with a pose, so scans load lazily) gives
    the coloured world points to render for candidate i. The query is resized and converted to gray once.
    ``threads`` > 1 scores candidates in parallel (same scores).
    """
    q = np.asarray(query_rgb)
    if q.ndim != 3 or q.shape[2] != 3:
        raise InLocError(f"DensePV: query image must be HxWx3 RGB, got shape {q.shape}")
    if (q.shape[1], q.shape[0]) != (query_camera.width, query_camera.height):
        raise InLocError(
            f"DensePV: query image is {q.shape[1]}x{q.shape[0]} but its camera is "
            f"{query_camera.width}x{query_camera.height}"
        )
    if not callable(points) and len(points) != len(poses):
        raise InLocError(f"DensePV: {len(poses)} poses but {len(points)} point sets")
    cam = render_camera(query_camera, cfg)
    gray = to_gray(_resize_to(q, cam.width, cam.height))
    todo = [i for i, pose in enumerate(poses) if pose is not None]

    def score(i: int) -> PVResult:
        xyz, rgb = points(i) if callable(points) else points[i]  # a callable must be thread-safe
        return _score_gray(gray, render_points(xyz, rgb, poses[i], cam, cfg.splat), cfg)

    scored = dict(zip(todo, thread_map(score, todo, threads)))
    return [scored[i] if i in scored else failed("no pose") for i in range(len(poses))]


def dedup_poses(
    todo: Sequence[int],
    scored: Sequence[int],
    poses: Mapping[int, Pose | None],
    floors: Mapping[int, str | None],
    cfg: PVConfig,
) -> tuple[list[int], dict[int, int]]:
    """Which candidates of ``todo`` DensePV must render, and which share another's rendering and score.

    With ``cfg.dedup_position_m`` > 0, a candidate whose pose agrees with that of an earlier one (within
    ``dedup_position_m`` and ``dedup_rotation_deg``, same floor) shares its score instead of being rendered
    again: the first such candidate among ``scored`` (already scored, in their order) and then the ones of
    ``todo`` to be rendered before it. ``poses`` and ``floors`` are keyed like ``todo`` and ``scored``.
    Returns (to render, in ``todo``'s order; {candidate: the candidate whose score it shares})."""
    dedup = cfg.dedup_position_m > 0
    render: list[int] = []
    share: dict[int, int] = {}
    for k in todo:
        p = poses[k]
        rep = None
        if dedup and p is not None:
            for j in [*scored, *render]:
                pj = poses[j]
                if pj is not None and floors[j] == floors[k]:
                    dt, dr = pose_error(pj, p)
                    if dt <= cfg.dedup_position_m and dr <= cfg.dedup_rotation_deg:
                        rep = j
                        break
        if rep is None:
            render.append(k)
        else:
            share[k] = rep
    return render, share


def select_best(results: Sequence[PVResult]) -> int | None:
    """Index of the highest DensePV score (first on ties); None when no candidate could be scored."""
    scores = np.array([r.score for r in results], float)
    if scores.size == 0 or not np.any(scores > 0):
        return None
    return int(np.argmax(scores))
