"""One typed configuration with named presets. Every threshold of the pipeline lives here.

Presets:
  * ``paper``   - the authors' implementation (NetVLAD + VGG16 conv5/conv3 + DensePV); needs the
                  NetVLAD weights file (see ``inloc.features.vgg16``).
  * ``default`` - offline, no weights: DenseVLAD retrieval + dense RootSIFT grids + DensePV.
  * ``fast``    - ``default`` with fewer candidates and binarized dense features.

Parameters tied to InLoc's image sizes (1600x1200 cutouts, 4032x3024 queries) are expressed relative
to image size here, with the conversion in the field comment.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, is_dataclass
from pathlib import Path
from typing import Any, Literal

from . import configcheck
from .configcheck import Fraction, NonNegFloat, NonNegInt, PosFloat, PosInt
from .errors import InLocError


@dataclass
class ImageConfig:
    max_side: PosInt = 1600          # images with a longer side are resized (antialiased) before features


@dataclass
class DenseVLADConfig:
    """DenseVLAD (Torii et al. CVPR 2015): RootSIFT on a dense grid at several scales, VLAD."""

    bin_sizes: tuple[PosInt, ...] = (4, 6, 8, 10)  # SIFT bin sizes (px): 16/24/32/40 px patches
    step: PosInt = 4                              # grid step (px) at the working resolution
    max_side: PosInt = 640                        # images are resized to this long side first
    smooth_ratio: NonNegFloat = 1 / 6             # gaussian sigma = bin / 6 (vl_phow magnif 6)
    contrast_threshold: NonNegFloat = 0.005       # raw-norm below this: descriptor dropped (vl_phow),
                                                  # so flat regions do not vote for a word
    vocab_size: PosInt = 128                      # k-means centres (faiss), learned on the database
    train_descriptors: PosInt = 200_000           # descriptors sampled to learn the vocabulary
    vocab_images: PosInt = 120                    # database images (evenly spread) the vocabulary is learned on
                                                  # (~1700 descriptors each for 200k: enough for 128 words)
    kmeans_iters: PosInt = 20                     # faiss k-means iterations
    power_norm: PosFloat = 0.5                    # signed power normalisation exponent
    whiten: bool = True                           # PCA-whitening learned on the database
    pca_dim: PosInt = 4096                        # output dimension (capped by database size - 1)
    whiten_train: PosInt = 4096                   # database VLADs sampled to learn the whitening (bounds
                                                  # memory: N x K*128 floats, and the N x N eigenproblem)
    whiten_reg: NonNegFloat = 0.0                 # eigenvalue floor = reg * largest eigenvalue: damps
                                                  # noise dims when whitening small databases
    seed: int = 0


@dataclass
class RetrievalGTConfig:
    """Retrieval ground truth (``inloc.retrieval.evaluate``): when does a database image see the query's surface?

    A database image is a positive when, on the same floor, >= ``min_overlap`` of its sampled 3D points project
    inside the query image (reference pose), seen from both cameras within ``max_angle_deg`` of each other and
    at distances within a factor ``max_scale``; images with no 3D fall back to pose proximity.
    """

    sample_step: PosInt = 8           # every n-th pixel (both axes) of the database XYZ is tested
    min_overlap: Fraction = 0.5       # fraction of the sampled valid points that must be visible; strict
                                      # on purpose: on redkitchen (all centres within 2 m) 0.1 / 60 deg / 2x
                                      # made ~85 % of the database positive, 0.5 / 30 deg / 1.5x ~10 %
    max_angle_deg: PosFloat = 30.0    # angle between the two viewing rays of a point
    max_scale: float = 1.5            # max ratio of the point's distances to the two camera centres
    fallback_distance_m: NonNegFloat = 1.5 # no-XYZ fallback: camera centres within this distance...
    fallback_angle_deg: NonNegFloat = 45.0 # ...and optical axes within this angle


@dataclass
class RetrievalConfig:
    method: Literal["densevlad", "netvlad"] = "densevlad"
    top_k: PosInt = 100                           # candidates shortlisted per query (paper: 100)
    restrict_to_floor: str | None = None
    netvlad_weights: str | None = None            # path; else searched in the torch hub cache
    netvlad_format: Literal["auto", "matlab", "pytorch"] = "auto"
    netvlad_bf16: bool = False                    # CPU bf16 autocast (benchmarks/RESULTS.md: ranking check)
    netvlad_channels_last: bool = False           # channels_last memory format (CPU speed only)
    densevlad: DenseVLADConfig = field(default_factory=DenseVLADConfig)
    gt: RetrievalGTConfig = field(default_factory=RetrievalGTConfig)  # recall@N ground truth


@dataclass
class DenseFeatureConfig:
    """Coarse + fine dense feature grids for DensePE.

    Defaults (measured, benchmarks/RESULTS.md "DensePE"): RootSIFT coarse 24 px bins / stride 16, fine
    6 px / stride 4 at 640 px, no sub-cell refinement: the most accurate setting on all three test beds,
    synthetic demo building 80 / 85 % within 0.10 / 0.25 m (16/8: 60 / 75 %), real wide-baseline redkitchen
    27 / 67 % (16/8: 23 / 63 %; both dense and sparse SIFT poses there disagree with the reference poses by
    ~2-5 deg), tiny building 4.6 cm median (16/8: 6.6 cm), for ~2.8x the CPU per pair (~120 vs ~43 ms
    match + homography) and 3.5x the memory (9.9 vs 2.8 MB float per database image). 16/16 + 8/8 is the
    fast choice. Parabola sub-cell refinement (``matching.refine``) sharpens matches where geometry is exact
    (3.2 -> 1.1 px median on a warped photo, tiny 6.6 -> 5.9 cm) but did not help on the real frames; the
    stride-4 last level only around matches (``matching.fine_subsample = 2``) neither. Binarization keeps
    ~75 % of the float matches exactly (97 % as many correct ones) at 1/32 of the descriptor memory.
    """

    kind: Literal["rootsift", "vgg16"] = "rootsift"  # "rootsift" (training-free) | "vgg16" (conv5/conv3 of NetVLAD)
    max_side: PosInt = 640        # working resolution (long side) of the dense grids
    upsample: bool = True         # smaller images are upsampled to max_side too: the same relative grid
                                  # for queries and cutouts (320x240 synthetic views: ~1-2 cm vs 4-12 cm)
    coarse_bin: PosInt = 24          # rootsift: coarse cell size (px) and stride (16/16 + 8/8: ~3x cheaper)
    coarse_stride: PosInt = 16
    fine_bin: PosInt = 6          # rootsift: fine cell size (px) and stride
    fine_stride: PosInt = 4
    smooth_ratio: NonNegFloat = 1 / 6  # gaussian sigma = bin * smooth_ratio before gradients
    min_contrast: NonNegFloat = 0.005   # cells with raw descriptor norm / bin^2 (gradient energy per bin area,
                                  # bin-size independent) below this are dropped (~7 % of a kitchen frame)
    binarize: bool = False        # sign-binarized descriptors + Hamming matching (paper sec. 5.3)
    binary_threshold: Literal["mean", "zero"] = "mean"  # "mean": sign(d - mean(d)), since RootSIFT is non-negative;
                                    # "zero": plain sign (the paper's CNN features)
    storage_dtype: Literal["float16", "float32"] = "float16"  # float grids on disk: "float16" (half the disk and read time; matched
                                    # in float32 after reading) | "float32" (paper: bit-exact features)


@dataclass
class MatchingConfig:
    coarse_neighbourhood: NonNegInt = 1    # fine search under the (2n+1)^2 coarse cells around a match
    mutual: bool = True
    refine: Literal["none", "parabola", "parabola2"] = "none"  # sub-cell refinement of fine matches: "none" | "parabola" (1-D
                                      # parabola fits on the similarity to the 3x3 neighbouring cells,
                                      # db side) | "parabola2" (both sides); see DenseFeatureConfig
    chunk: PosInt = 1024              # coarse matches processed per batch (bounds memory)
    fine_subsample: PosInt = 1          # k > 1: fine matching on every k-th fine cell, then again at full
                                      # fine resolution in (2k-1)^2 windows around each match only
    coarse_cache_mb: NonNegInt = 512       # coarse grids kept in memory by a Localizer (LRU): a batch of queries
                                      # re-reads the same shortlisted images (~0.6 MB each at 640x480)
    fine_gemm: Literal["numpy", "torch"] = "numpy"  # BLAS of the fine windows' batched products: numpy's | torch's
                                      # bmm (before; as fast, but the default path then needs torch: ~1.8 s
                                      # more to start each process). The sums round differently
    compact_windows: bool = True      # fine windows cut to their valid cells, batched by length (same matches;
                                      # False = every window padded to (2n+1)^2 coarse cells, as before)
    compact_batch: PosInt = 16        # window pairs per batched product when compacted (similar lengths)


@dataclass
class HomographyConfig:
    """Verification of tentative matches by up to two homographies (paper: re-ranking 100 -> 10)."""

    enabled: bool = True
    method: Literal["usac", "ransac", "magsac"] = "usac"  # cv2 estimator: "usac" (LO-RANSAC, the paper's local optimisation;
                                      # ~10x faster than "ransac" at 10k iterations, same inliers) | "magsac"
    max_homographies: NonNegInt = 2
    ransac_iters: PosInt = 10_000
    confidence: Fraction = 0.999
    threshold_rel: PosFloat = 0.05      # inlier transfer error / image width (10 conv3 cells = 80 px @ 1600)
    min_inliers_rel: NonNegFloat = 0.0133  # accept a homography only with > this * (fine cells) inliers
                                      # (400 of 200x150 conv3 cells at 1600x1200)
    min_tentatives: NonNegInt = 10
    rerank_top: PosInt = 10           # candidates kept for pose estimation
    rerank_level: Literal["fine", "coarse"] = "coarse"  # matches verified to re-rank the shortlist: "fine" = coarse-to-fine
                                      # for every shortlisted image (paper); "coarse" = coarse mutual NN only
                                      # (~10x cheaper per pair: the fine level is matched for the top
                                      # rerank_top only, where the pose needs it)
    retrieval_weight: float = 1.0     # re-rank score = weight * retrieval score + inliers
    max_tentatives: NonNegInt = 256         # > 0: each RANSAC fit sees at most this many tentatives (evenly spread),
                                      # its inliers are then counted over ALL of them (the counts only rank
                                      # images); 0 = RANSAC on every tentative (paper)
    rerank_first: NonNegInt = 30            # > 0: verify only the first n shortlisted images, pose + DensePV their
                                      # top candidates, and stop there if the answer is accepted with
                                      # >= early_min_agreeing agreeing candidates; else verify the rest of
                                      # the shortlist as usual (0 = the whole shortlist at once, paper)
    early_min_agreeing: PosInt = 3       # agreeing candidates an early answer needs (acceptance's n_agreeing)
    early_skip_pv: bool = True           # the head stage skips DensePV when no group of early_min_agreeing poses
                                         # agrees (no early answer is possible); False = score the head anyway
    early_top: PosInt = 10               # candidates the first stage poses and verifies (<= rerank_top); the
                                         # full stage adds the rest of its top rerank_top. 5 measured faster
                                         # (real wide0.75 1.02 vs 1.12 s) but lost 0.25 m answers whose best
                                         # candidate was 6th-10th of the head (wide1.0: 15 vs 18 of 30)


@dataclass
class PnPConfig:
    threshold_deg: PosFloat = 1.0     # angular inlier threshold; pixels = f * tan(1 deg)
    max_iters: PosInt = 1000
    min_iters: NonNegInt = 100
    confidence: Fraction = 0.95
    refine_iters: NonNegInt = 10          # non-linear refinement rounds on the inliers (LO)
    min_matches: PosInt = 6
    xyz_interpolation: Literal["nearest", "bilinear"] = "nearest"  # lookup of database 3D
    input: Literal["tentatives", "homography_inliers"] = "tentatives"  # matches P3P gets: every fine
                                      # tentative | only those the homography verification of the fine
                                      # matches keeps (authors' code; ``matching.homography.inlier_matches``);
                                      # measured in benchmarks/RESULTS.md "P3P input"


@dataclass
class PVConfig:
    """DensePV: render the scan from the candidate pose, compare DenseRootSIFT with the query."""

    enabled: bool = True
    render_scale: PosFloat | None = None    # fixed scale of the query size; None = auto
    render_target_pixels: PosInt = 504 * 378 # auto scale: ~the paper's 1/8 of 4032x3024 (never > 1)
    point_source: Literal["scan", "nearby"] = "nearby"  # "scan": only the candidate's scan (paper) | "nearby": plus the
                                            # scans of the same floor whose views centre within
                                            # nearby_radius_m of the candidate pose (fuses RGB-D frames;
                                            # fills what one scan does not see)
    nearby_radius_m: NonNegFloat = 1.5
    max_scans: PosInt = 8                   # "nearby": at most this many scans (closest first)
    max_points: PosInt = 3_000_000            # random subsample above this (bounds rendering time)
    cache_scans: NonNegInt = 16                # scan point clouds kept in memory by the localizer
    cull_grid: NonNegInt = 16                  # > 0: frustum culling on a G^3 grid per scan (the same rendering,
                                            # less work: verify/points.py); 0 = every point to the renderer
    cull_cache_mb: NonNegFloat = 512           # binned scans kept for culling (4 bytes a point: 512 MB = 134 M points)
    splat: PosInt = 1                       # point splat size in pixels (1 = paper)
    fill_holes: bool = False                # inpaint blank pixels before DenseSIFT (paper footnote)
    sift_bin: PosInt = 8
    sift_step: PosInt = 4
    sift_smooth: NonNegFloat = 8 / 6
    contrast_threshold: NonNegFloat = 0.005
    contrast_measure: Literal["mass", "l2"] = "mass"  # what the threshold tests: "mass" = VLFeat's dsift norm (sum of
                                            # raw bins / (3 bin + 1)^2, as vl_phow in the paper) | "l2"
    min_mask_fraction: Fraction = 0.1         # below this fraction of rendered pixels the score is 0: a pose
                                            # that sees almost none of the map cannot be verified, and its
                                            # few descriptors gave wrong poses top scores (0 in `paper`)
    missing_scans: str = "error"            # a database scan without its point-cloud file: "error" = the
                                            # build fails naming the file | "skip" = build anyway with a
                                            # warning; candidates of that scan get DensePV score 0
    shared_query_grid: bool = False         # True: query DenseRootSIFT once per query (normalised over the
                                            # whole image) instead of per candidate mask (paper); faster,
                                            # approximate at mask borders
    dedup_position_m: NonNegFloat = 0.05          # > 0: candidates whose poses agree within this distance...
    dedup_rotation_deg: NonNegFloat = 2.0         # ...and angle share one rendering and score (the first scored of
                                            # them); 0 = every candidate rendered (paper). Real wide-baseline
                                            # frames: ~5 distinct poses among the top 10 at 5 cm / 2 deg


@dataclass
class AcceptanceConfig:
    """When is the best pose trusted? Queries failing this are reported 'rejected' with evidence.

    Rule (``inloc.verify.acceptance.decide``): the best candidate (highest DensePV score) needs
    ``min_inliers`` PnP inliers, ``min_inlier_ratio``, ``min_pv_score`` and ``min_coverage`` (fraction of
    the ``coverage_grid`` query cells holding one of its inliers); its PV score must exceed
    ``min_pv_margin`` x the best score of a candidate whose pose DISAGREES with it; and agreeing candidates
    (same pose within ``agree_position_m`` / ``agree_rotation_deg``) from at least ``min_agreeing``
    DISTINCT database views must support it (``distinct_views``: "scan_or_pose" = images of one scan (the
    cutouts of a panorama) or database cameras within ``same_view_m`` and ``same_view_deg`` are one view;
    "pose" = the camera test alone (the default before: two cutouts of one panorama 30 deg apart were two
    views); "scan"; "image" = every image votes, the rule before issue 17) unless its own evidence is strong
    (``strong_coverage``, ``strong_inlier_ratio``, ``strong_pv_score``).
    Why distinct views (issue 17): near-duplicate database images (neighbouring frames of a recording, the
    cutouts of one scan) give near-identical poses, right or wrong; 2-4 such "agreeing" neighbours let wrong
    poses of an unmapped room through. Counted per view, a RIGHT kitchen answer's ten candidates are one
    view too (benchmarks/RESULTS.md "Unmapped places"), so a lone view must carry its own evidence, and the
    evidence that separates right from unmapped answers there is the inliers' spread over the query:
    coverage of 16 x 12 cells 0.03-0.09 for SUN3D frames against kitchen databases, >= 0.12 for right kitchen
    answers (the inlier ratio overlaps: 0.078 vs 0.077).
    Held out (issue 16): ``strong_coverage`` = 0.11 was chosen on the tune cases of benchmarks/unmapped.py
    only (tiny building; kitchen 300-599 database, queries 600-999, SUN3D): every value in 0.10-0.15 kept
    29/31 right and accepted 0 of 28 unmapped there; 0.11 is the low end (keep recall). The older values
    (``min_pv_margin`` 1.2, ``strong_inlier_ratio`` 0.25, ``min_inliers`` 15) were tuned in-sample on the demo
    and the redkitchen near/wide splits (benchmarks/densepv.py); the tune cases confirm them (margin >= 1.1
    with distinct views, >= 1.2 with per-image votes: 0 wrong; strong ratio 0.09-0.4: the same decisions).
    Absolute PV scores are not comparable across data (sensor, texture, point density), so no absolute PV
    threshold is used by default. Look-alike rooms with identical prints, doors and carpets (the synthetic
    building's floors with ``decor="shared"``) defeat any rule on match evidence: the wrong answers accepted
    there have >= 92 % of their PnP inliers on a texture the database shows too (benchmarks/unmapped.py
    ``lookalike``), and no measured evidence (DensePV agreement over the whole query, rendered extent, error
    inside vs outside the inlier area, inlier margin over the runner-up pose) separates them from right
    real-frame answers (benchmarks/RESULTS.md "Unmapped places"): restrict retrieval to the floor when it is
    known.
    """

    enabled: bool = True
    min_inliers: NonNegInt = 15
    min_inlier_ratio: Fraction = 0.0
    min_pv_score: float = 0.0
    agree_position_m: NonNegFloat = 0.5          # candidates whose poses agree within this distance...
    agree_rotation_deg: NonNegFloat = 10.0       # ...and angle vote for each other
    min_agreeing: PosInt = 2                  # votes needed (1 = the best pose alone); DensePV: 2, see above
    # added by DensePV (combined rule, see inloc.verify.acceptance): a lone winner (support below
    # min_agreeing) is still accepted when its own evidence is strong; and the winner's PV score must beat
    # the best DISAGREEING candidate's by this factor (1.0 = off: the argmax always passes)
    strong_pv_score: float = float("inf")
    strong_inlier_ratio: NonNegFloat = 0.25
    min_pv_margin: NonNegFloat = 1.2
    # independent evidence (issue 17): agreeing candidates vote once per distinct database VIEW
    distinct_views: Literal["image", "scan", "pose", "scan_or_pose"] = "scan_or_pose"  # who votes: every image | scan |
                                                  # camera pose below | same scan or close pose = one view
    same_view_m: NonNegFloat = 0.5                # database cameras within this distance...
    same_view_deg: NonNegFloat = 30.0             # ...and optical-axis angle are one view
    coverage_grid: tuple[PosInt, PosInt] = (16, 12)  # (cols, rows) query cells for the PnP inliers' coverage
    min_coverage: Fraction = 0.0               # best pose's inliers must fill this fraction of the cells
    strong_coverage: NonNegFloat = 0.11        # a lone winner whose inliers cover this much is accepted (> 1 = off)


@dataclass
class EvalConfig:
    thresholds_m: tuple[PosFloat, ...] = (0.25, 0.5, 1.0)
    threshold_deg: PosFloat = 10.0
    fine_threshold: tuple[float, float] = (0.05, 5.0)
    curve_max_m: PosFloat = 2.0
    curve_points: PosInt = 201          # samples of the recall curve over 0..curve_max_m (1 cm steps at 2 m)


@dataclass
class BaselineConfig:
    """Baselines of the paper's Table 1 / Figure 5 (issue 8): SparsePE, Direct 2D-3D, BoW (DisLoc family).

    Sparse features are OpenCV SIFT (DoG) as RootSIFT: the paper's affine-covariant Hessian-affine
    detector is not available in our dependencies.
    """

    sift_max_side: PosInt = 1600           # images are resized (antialiased) to this long side before SIFT
    sift_max_features: NonNegInt = 8000       # strongest keypoints kept per image (0 = all)
    sift_contrast: NonNegFloat = 0.02         # cv2 SIFT contrastThreshold (cv2 default 0.04; lower for weak texture)
    sift_edge: float = 10.0              # cv2 SIFT edgeThreshold
    match_mutual: bool = True            # SparsePE tentatives: mutual nearest neighbours
    match_ratio: Fraction | None = None  # Lowe ratio; None = no ratio test (paper: "not applied")
    verify_model: Literal["fundamental", "homography"] = "fundamental"  # SparsePE spatial verification: "fundamental" | "homography"
    verify_threshold_rel: PosFloat = 0.005 # RANSAC threshold / image width (8 px at 1600 px)
    verify_iters: PosInt = 5000
    verify_confidence: Fraction = 0.999
    verify_min_inliers: NonNegInt = 12        # fewer verified matches -> candidate scores 0
    pose_top: PosInt = 10                # re-ranked candidates that get a P3P-LO-RANSAC (paper: 10)
    direct_top_images: PosInt = 5          # Direct 2D-3D: matches of the images with most matches pooled
    direct_index: str = "Flat"           # faiss index_factory string of the 3D descriptor set
    bow_vocab_size: PosInt = 4096          # k-means words (paper's DisLoc: 200K; capped by data)
    bow_train_descriptors: PosInt = 100_000  # k-means sample (CPU cost ~ sample x words x iters)
    bow_kmeans_iters: PosInt = 10
    bow_he_bits: PosInt = 64             # Hamming-embedding signature length
    bow_he_threshold: NonNegInt = 24          # max Hamming distance of a match (Jegou et al. 2008: 24 of 64)
    bow_he_sigma: PosFloat = 16.0          # match weight exp(-h^2 / sigma^2)
    bow_burstiness: bool = True          # intra-image burstiness normalisation (Jegou et al. 2009)
    seed: int = 0


@dataclass
class QueryCameraConfig:
    """Intrinsics of a query that comes without them (``inloc localize`` files, ``inloc serve`` uploads)."""

    use_exif_focal: bool = True   # EXIF FocalLengthIn35mmFilm -> f = f35 / 36 mm * long side (px); False or
                                  # absent: InLoc's iPhone 7 intrinsics (f = 3136 px at 4032x3024) scaled


@dataclass
class ServeConfig:
    """``inloc serve``: the HTTP localization service (``inloc.service``)."""

    host: str = "127.0.0.1"
    port: int = 8000
    max_waiting: int = 4          # requests queued behind the one being localized; more -> 503 at once
    max_upload_mb: float = 20.0   # request body limit (413 above)
    max_pixels: int = 40_000_000  # decoded image size limit (checked on the header, before decoding)
    keep_results: int = 32        # recent results whose images the page can fetch (LRU)
    max_connections: int = 64     # uvicorn limit_concurrency: open connections beyond this get 503
    map_points: int = 30_000      # points drawn on the top-down floor map
    map_height_band_m: float = 1.0  # ... those within this height of the database cameras (walls, furniture)
    preview_side: int = 640       # long side of the query / database / rendering images served to the page


@dataclass
class Config:
    name: str = "default"
    image: ImageConfig = field(default_factory=ImageConfig)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    dense: DenseFeatureConfig = field(default_factory=DenseFeatureConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    homography: HomographyConfig = field(default_factory=HomographyConfig)
    pnp: PnPConfig = field(default_factory=PnPConfig)
    pv: PVConfig = field(default_factory=PVConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    baselines: BaselineConfig = field(default_factory=BaselineConfig)  # issue 8
    query_camera: QueryCameraConfig = field(default_factory=QueryCameraConfig)
    serve: ServeConfig = field(default_factory=ServeConfig)  # issue 15
    num_threads: PosInt = 2  # threads the Localizer runs its stages on (features, coarse matching, homographies,
                             # PnP, DensePV); results do not depend on it
    pin_library_threads: bool = True  # a Localizer sets BLAS / torch / faiss / OpenCV's own thread pools to one
                                      # thread: it parallelises itself (num_threads), and nested pools
                                      # oversubscribe the cores (measured: faiss' OpenMP search 7x slower on a
                                      # loaded machine)

    def __post_init__(self) -> None:
        configcheck.check(self)  # every field against its type hint (``inloc.configcheck``)

    # ---------------------------------------------------------------------------------- I/O
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Config":
        """A validated Config; missing keys take their defaults, unknown keys and bad values raise InLocError."""
        if not isinstance(d, dict):
            raise InLocError(f"a config must be a JSON object, got {type(d).__name__}")
        return configcheck.from_dict(cls, d)

    def save(self, path: str | Path) -> None:
        from .datasets.imageio import write_text

        write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "Config":
        p = Path(path)
        if not p.is_file():
            raise InLocError("config file not found", p)
        try:
            return cls.from_dict(json.loads(p.read_text()))
        except json.JSONDecodeError as e:
            raise InLocError(f"invalid config JSON ({e})", p) from None
        except InLocError as e:
            raise InLocError(str(e), p) from None

    def replace(self, **overrides: Any) -> "Config":
        """A validated copy with dotted overrides, e.g. ``cfg.replace(**{"retrieval.top_k": 50})``; a section
        may be replaced whole (a dict or a config dataclass). ``self`` is never modified."""
        d = self.to_dict()
        for key, value in overrides.items():
            configcheck.hint_of(Config, key)  # unknown keys: "did you mean"
            node = d
            *parents, leaf = key.split(".")
            for p in parents:
                node = node[p]
            node[leaf] = dataclasses.asdict(value) if is_dataclass(value) and not isinstance(value, type) else value
        return Config.from_dict(d)

    def replace_text(self, overrides: dict[str, str]) -> "Config":
        """``replace`` with command-line strings (``--set key=value``), each parsed to its field's type:
        int, float (``inf``), bool (true/false), ``none``, tuples (``4,6,8`` or ``[4,6,8]``), choices."""
        return self.replace(**{k: configcheck.parse_text(v, configcheck.hint_of(Config, k), k)
                               for k, v in overrides.items()})


def _paper() -> Config:
    c = Config(name="paper")
    c.retrieval.method = "netvlad"
    c.dense.kind = "vgg16"
    c.dense.max_side = 1600
    c.homography.rerank_level = "fine"
    c.pnp.input = "homography_inliers"  # the authors hand P3P the homography inliers only
    c.dense.storage_dtype = "float32"
    # pv.render_scale stays auto: it gives exactly the paper's 1/8 (504x378) for 4032x3024 queries and
    # the same pixel count for smaller ones
    c.pv.point_source = "scan"    # the ONE scan behind the candidate's database image
    c.pv.min_mask_fraction = 0.0
    c.acceptance.enabled = False  # the paper always answers with the best pose
    # the authors verify the whole shortlist with RANSAC on every tentative and render every candidate
    c.homography.max_tentatives, c.homography.rerank_first = 0, 0
    c.pv.dedup_position_m = c.pv.dedup_rotation_deg = 0.0
    return c


def _fast() -> Config:
    c = Config(name="fast")
    c.retrieval.top_k = 30
    c.homography.rerank_top = 5
    c.dense.binarize = True
    # the 16/16 + 8/8 grids: ~3x cheaper per pair than the default 24x16 / 6x4 (RESULTS.md "DensePE")
    c.dense.coarse_bin, c.dense.fine_bin, c.dense.fine_stride = 16, 8, 8
    c.retrieval.densevlad.step = 6  # 0.17 vs 0.38 s per 640x480 image; same redkitchen R@5/R@10 (RESULTS.md)
    c.homography.rerank_first = 0   # 30 shortlisted: staging measured slower on the demo (0.79 vs 0.73 s)
    # DensePV at 320x240: 2.5x fewer pixels to describe per candidate; demo (72 cutouts, 20 queries): 10 vs 9
    # within 0.25 m, 12 localized either way, 2 vs 3 wrong, CPU 0.66 vs 0.91 s (RESULTS.md "Query cost")
    c.pv.render_target_pixels = 320 * 240
    return c


PRESETS = {"default": Config, "paper": _paper, "fast": _fast}


def get_config(name: str = "default") -> Config:
    """A fresh Config of a named preset, or loaded from a JSON file path."""
    if name in PRESETS:
        cfg = PRESETS[name]()
        configcheck.check(cfg)  # presets are made by attribute assignment: check them too
        return cfg
    if name.endswith(".json"):
        return Config.load(name)
    raise InLocError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)} or a .json file")
