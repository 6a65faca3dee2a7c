"""DensePE matching: coarse-to-fine dense matches, homography verification and re-ranking."""

from .coarse_to_fine import Matches, match_coarse_to_fine
from .homography import HomographyResult, rerank, verify

__all__ = ["HomographyResult", "Matches", "match_coarse_to_fine", "rerank", "verify"]
