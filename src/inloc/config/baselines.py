"""Baseline settings (``cfg.baselines``): the paper's comparison methods, not the InLoc pipeline."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..configcheck import Fraction, NonNegFloat, NonNegInt, PosFloat, PosInt


@dataclass
class BaselineConfig:
    """Baselines of the paper's Table 1 / Figure 5 (issue 8): SparsePE, Direct 2D-3D, BoW (DisLoc family).

    Sparse features are OpenCV SIFT (DoG) as RootSIFT: the paper's affine-covariant Hessian-affine
    detector is not available in our dependencies.
    """

    sift_max_side: PosInt = 1600  # images are resized (antialiased) to this long side before SIFT
    sift_max_features: NonNegInt = 8000  # strongest keypoints kept per image (0 = all)
    sift_contrast: NonNegFloat = 0.02  # cv2 SIFT contrastThreshold (cv2 default 0.04)
    sift_edge: float = 10.0  # cv2 SIFT edgeThreshold
    match_mutual: bool = True  # SparsePE tentatives: mutual nearest neighbours
    match_ratio: Fraction | None = None  # Lowe ratio; None = no ratio test (paper: "not applied")
    verify_model: Literal["fundamental", "homography"] = "fundamental"  # SparsePE spatial verification model
    verify_threshold_rel: PosFloat = 0.005  # RANSAC threshold / image width (8 px at 1600 px)
    verify_iters: PosInt = 5000  # RANSAC iterations
    verify_confidence: Fraction = 0.999  # RANSAC confidence
    verify_min_inliers: NonNegInt = 12  # fewer verified matches -> candidate scores 0
    pose_top: PosInt = 10  # re-ranked candidates that get a P3P-LO-RANSAC (paper: 10)
    direct_top_images: PosInt = 5  # Direct 2D-3D: matches of the images with most matches pooled
    direct_index: str = "Flat"  # faiss index_factory string of the 3D descriptor set
    bow_vocab_size: PosInt = 4096  # k-means words (paper's DisLoc: 200K; capped by data)
    bow_train_descriptors: PosInt = 100_000  # k-means sample
    bow_kmeans_iters: PosInt = 10  # k-means iterations
    bow_he_bits: PosInt = 64  # Hamming-embedding signature length (bits)
    bow_he_threshold: NonNegInt = 24  # max Hamming distance of a match (Jegou et al. 2008: 24 of 64)
    bow_he_sigma: PosFloat = 16.0  # match weight exp(-h^2 / sigma^2)
    bow_burstiness: bool = True  # intra-image burstiness normalisation (Jegou et al. 2009)
    seed: int = 0  # k-means and sampling seed
