"""The pipeline's stage sections of the configuration (``inloc.config``): one dataclass per stage.

Every field has a one-line comment (what it is, unit); the measurements behind the defaults are in
benchmarks/RESULTS.md. Parameters tied to InLoc's image sizes (1600x1200 cutouts, 4032x3024 queries) are
relative to image size, with the conversion in the comment.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ..configcheck import Fraction, NonNegFloat, NonNegInt, PosFloat, PosInt


@dataclass
class ImageConfig:
    max_side: PosInt = 1600  # images with a longer side are resized (antialiased) before features


@dataclass
class DenseVLADConfig:
    """DenseVLAD (Torii et al. CVPR 2015): RootSIFT on a dense grid at several scales, VLAD."""

    bin_sizes: tuple[PosInt, ...] = (4, 6, 8, 10)  # SIFT bin sizes (px): 16/24/32/40 px patches
    step: PosInt = 4  # grid step (px) at the working resolution
    max_side: PosInt = 640  # images are resized to this long side first (px)
    smooth_ratio: NonNegFloat = 1 / 6  # gaussian sigma = bin * ratio (vl_phow magnif 6)
    contrast_threshold: NonNegFloat = 0.005  # descriptors of lower raw norm are dropped (vl_phow)
    vocab_size: PosInt = 128  # k-means centres (faiss), learned on the database
    train_descriptors: PosInt = 200_000  # descriptors sampled to learn the vocabulary
    vocab_images: PosInt = 120  # database images (evenly spread) the vocabulary is learned on
    kmeans_iters: PosInt = 20  # faiss k-means iterations
    power_norm: PosFloat = 0.5  # signed power normalisation exponent
    whiten: bool = True  # PCA-whitening learned on the database
    pca_dim: PosInt = 4096  # output dimension (capped by database size - 1)
    whiten_train: PosInt = 4096  # database VLADs sampled to learn the whitening (bounds memory)
    whiten_reg: NonNegFloat = 0.0  # eigenvalue floor, x the largest eigenvalue (small databases)
    seed: int = 0  # sampling and k-means seed


@dataclass
class RetrievalGTConfig:
    """Retrieval ground truth (``inloc.retrieval.evaluate``): when does a database image see the query's surface?

    A database image is a positive when, on the same floor, >= ``min_overlap`` of its sampled 3D points project
    inside the query image (reference pose), seen from both cameras within ``max_angle_deg`` of each other and
    at distances within a factor ``max_scale``; images with no 3D fall back to pose proximity.
    """

    sample_step: PosInt = 8  # every n-th pixel (both axes) of the database XYZ is tested
    min_overlap: Fraction = 0.5  # fraction of the sampled valid points that must be visible
    max_angle_deg: PosFloat = 30.0  # max angle between the two viewing rays of a point (deg)
    max_scale: float = 1.5  # max ratio of the point's distances to the two camera centres
    fallback_distance_m: NonNegFloat = 1.5  # no-XYZ fallback: camera centres within this distance (m)...
    fallback_angle_deg: NonNegFloat = 45.0  # ...and optical axes within this angle (deg)


@dataclass
class RetrievalConfig:
    method: Literal["densevlad", "netvlad"] = "densevlad"  # global descriptor of the shortlist
    top_k: PosInt = 100  # candidates shortlisted per query (paper: 100)
    restrict_to_floor: str | None = None  # retrieve from this floor / scene only
    netvlad_weights: str | None = None  # path; else searched in the torch hub cache
    netvlad_format: Literal["auto", "matlab", "pytorch"] = "auto"  # weights file format
    netvlad_channels_last: bool = False  # channels_last memory format (CPU speed only)
    densevlad: DenseVLADConfig = field(default_factory=DenseVLADConfig)
    gt: RetrievalGTConfig = field(default_factory=RetrievalGTConfig)  # recall@N ground truth


@dataclass
class DenseFeatureConfig:
    """Coarse + fine dense feature grids for DensePE (benchmarks/RESULTS.md "DensePE": the defaults are the
    most accurate grids measured; ``fast`` uses 16/16 + 8/8)."""

    kind: Literal["rootsift", "vgg16"] = "rootsift"  # "rootsift" (training-free) | "vgg16" (conv5/conv3 of NetVLAD)
    max_side: PosInt = 640  # working resolution (long side, px) of the dense grids
    upsample: bool = True  # smaller images are upsampled to max_side too (one relative grid)
    coarse_bin: PosInt = 24  # rootsift: coarse cell size (px)
    coarse_stride: PosInt = 16  # rootsift: coarse cell stride (px)
    fine_bin: PosInt = 6  # rootsift: fine cell size (px)
    fine_stride: PosInt = 4  # rootsift: fine cell stride (px)
    smooth_ratio: NonNegFloat = 1 / 6  # gaussian sigma = bin * smooth_ratio before gradients
    min_contrast: NonNegFloat = 0.005  # cells of lower raw descriptor norm / bin^2 are dropped
    binarize: bool = False  # sign-binarized descriptors + Hamming matching (paper sec. 5.3)
    binary_threshold: Literal["mean", "zero"] = "mean"  # "mean": sign(d - mean(d)) (RootSIFT) | "zero": sign(d) (CNN)
    storage_dtype: Literal["float16", "float32"] = "float16"  # float grids on disk (matched in float32)


@dataclass
class MatchingConfig:
    coarse_neighbourhood: NonNegInt = 1  # fine search under the (2n+1)^2 coarse cells around a match
    mutual: bool = True  # mutual nearest neighbours (else each query cell's nearest)
    refine: Literal["none", "parabola"] = "none"  # sub-cell refinement of fine matches (db side)
    coarse_cache_mb: NonNegInt = 512  # coarse grids kept in memory by a Localizer (LRU, MB)
    compact_batch: PosInt = 16  # fine window pairs per batched product (similar lengths)


@dataclass
class HomographyConfig:
    """Verification of tentative matches by up to two homographies (paper: re-ranking 100 -> 10)."""

    enabled: bool = True  # re-rank the shortlist by homography inliers
    method: Literal["usac", "ransac", "magsac"] = "usac"  # cv2 estimator ("usac": LO-RANSAC)
    max_homographies: NonNegInt = 2  # homographies fitted in turn on the remaining tentatives
    ransac_iters: PosInt = 10_000  # RANSAC iterations per homography
    confidence: Fraction = 0.999  # RANSAC confidence
    threshold_rel: PosFloat = 0.05  # inlier transfer error / image width (80 px @ 1600)
    min_inliers_rel: NonNegFloat = 0.0133  # a homography needs > this * (fine cells) inliers (400 @ 1600x1200)
    min_tentatives: NonNegInt = 10  # fewer tentatives: no homography
    rerank_top: PosInt = 10  # candidates kept for pose estimation
    rerank_level: Literal["fine", "coarse"] = "coarse"  # matches that re-rank: coarse-to-fine (paper) | coarse only
    retrieval_weight: float = 1.0  # re-rank score = weight * retrieval score + inliers
    max_tentatives: NonNegInt = 256  # > 0: each RANSAC fit sees at most this many tentatives; 0 = all (paper)
    rerank_first: NonNegInt = 30  # > 0: verify the first n shortlisted, stop there if accepted; 0 = all (paper)
    early_min_agreeing: PosInt = 3  # agreeing candidates an early answer needs
    early_top: PosInt = 10  # candidates the head stage poses and verifies (<= rerank_top)


@dataclass
class PnPConfig:
    threshold_deg: PosFloat = 1.0  # angular inlier threshold (deg); pixels = f * tan(1 deg)
    max_iters: PosInt = 1000  # LO-RANSAC iterations at most
    min_iters: NonNegInt = 100  # LO-RANSAC iterations at least
    confidence: Fraction = 0.95  # RANSAC confidence
    refine_iters: NonNegInt = 10  # non-linear refinement rounds on the inliers (LO)
    min_matches: PosInt = 6  # fewer matches: no pose
    xyz_interpolation: Literal["nearest", "bilinear"] = "nearest"  # lookup of database 3D
    input: Literal["tentatives", "homography_inliers"] = "tentatives"  # P3P's matches: all | homography inliers


@dataclass
class PVConfig:
    """DensePV: render the scan from the candidate pose, compare DenseRootSIFT with the query."""

    enabled: bool = True  # score candidates by DensePV (else by PnP inliers)
    render_scale: PosFloat | None = None  # fixed scale of the query size; None = auto
    render_target_pixels: PosInt = 504 * 378  # auto scale: ~the paper's 1/8 of 4032x3024 (never > 1)
    point_source: Literal["scan", "nearby"] = "nearby"  # the candidate's scan (paper) | plus nearby scans
    nearby_radius_m: NonNegFloat = 1.5  # "nearby": scans whose views centre within this (m)
    max_scans: PosInt = 8  # "nearby": at most this many scans (closest first)
    max_points: PosInt = 3_000_000  # random subsample above this (bounds rendering time)
    cache_scans: NonNegInt = 16  # scan point clouds kept in memory by the localizer
    cull_grid: NonNegInt = 16  # > 0: frustum culling on a G^3 grid per scan (same rendering)
    cull_cache_mb: NonNegFloat = 512  # binned scans kept for culling (MB, 4 bytes a point)
    splat: PosInt = 1  # point splat size (px; 1 = paper)
    fill_holes: bool = False  # inpaint blank pixels before DenseSIFT (paper footnote)
    sift_bin: PosInt = 8  # DenseRootSIFT bin size (px)
    sift_step: PosInt = 4  # DenseRootSIFT grid step (px)
    sift_smooth: NonNegFloat = 8 / 6  # gaussian sigma before gradients (px)
    contrast_threshold: NonNegFloat = 0.005  # descriptors of lower VLFeat contrast are zeroed
    min_mask_fraction: Fraction = 0.1  # a rendering covering less of the image scores 0
    missing_scans: str = "error"  # scan without its point file: "error" (build fails) | "skip" (score 0)
    dedup_position_m: NonNegFloat = 0.05  # > 0: candidates within this distance (m)...
    dedup_rotation_deg: NonNegFloat = 2.0  # ...and angle (deg) share one rendering; 0 = all rendered (paper)


@dataclass
class AcceptanceConfig:
    """When is the best pose trusted? Queries failing this are reported 'rejected' with evidence.

    The best candidate needs enough PnP inliers, inlier ratio, PV score and inlier coverage of the query, a
    PV score ``min_pv_margin`` x that of any disagreeing candidate, and ``min_agreeing`` agreeing candidates
    from distinct database views unless its own evidence is strong. The rule: ``inloc.verify.acceptance``;
    the thresholds' measurements: benchmarks/RESULTS.md "Unmapped places".
    """

    enabled: bool = True  # False: always answer with the best pose (paper)
    min_inliers: NonNegInt = 15  # PnP inliers of the best pose
    min_inlier_ratio: Fraction = 0.0  # PnP inliers / matches of the best pose
    min_pv_score: float = 0.0  # DensePV score of the best pose
    agree_position_m: NonNegFloat = 0.5  # candidates whose poses agree within this distance (m)...
    agree_rotation_deg: NonNegFloat = 10.0  # ...and angle (deg) vote for each other
    min_agreeing: PosInt = 2  # votes needed (1 = the best pose alone)
    strong_pv_score: float = float("inf")  # a lone winner with this PV score is accepted
    strong_inlier_ratio: NonNegFloat = 0.25  # ...or with this inlier ratio
    min_pv_margin: NonNegFloat = 1.2  # winner's PV score / best disagreeing one's (1.0 = off)
    distinct_views: Literal["image", "scan", "pose", "scan_or_pose"] = "scan_or_pose"  # what counts as one view
    same_view_m: NonNegFloat = 0.5  # database cameras within this distance (m)...
    same_view_deg: NonNegFloat = 30.0  # ...and optical-axis angle (deg) are one view
    coverage_grid: tuple[PosInt, PosInt] = (16, 12)  # (cols, rows) query cells for the inliers' coverage
    min_coverage: Fraction = 0.0  # fraction of the cells the best pose's inliers must fill
    strong_coverage: NonNegFloat = 0.11  # ...or a lone winner's inliers must cover (> 1 = off)


@dataclass
class EvalConfig:
    thresholds_m: tuple[PosFloat, ...] = (0.25, 0.5, 1.0)  # recall thresholds (m)
    threshold_deg: PosFloat = 10.0  # rotation threshold of every recall (deg)
    fine_threshold: tuple[float, float] = (0.05, 5.0)  # (m, deg) of the fine recall
    curve_max_m: PosFloat = 2.0  # recall curve range (m)
    curve_points: PosInt = 201  # samples of the recall curve over 0..curve_max_m


@dataclass
class QueryCameraConfig:
    """Intrinsics of a query that comes without them (``inloc localize`` files, ``inloc serve`` uploads)."""

    use_exif_focal: bool = True  # EXIF FocalLengthIn35mmFilm -> f = f35 / 36 mm * long side (px); else iPhone 7's
    min_fov_deg: PosFloat = 1.0  # plausible field of view across the long side, lower bound (deg; a 1000 mm lens)
    max_fov_deg: PosFloat = 170.0  # ... upper bound (deg; iPhone 7: 65)
    max_focal_aspect: PosFloat = 2.0  # fx / fy must lie within [1 / this, this]
