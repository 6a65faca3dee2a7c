"""Dataset readers/writers and the in-memory model."""

from .model import ArrayPoints, ArrayXYZ, DatabaseImage, Dataset, Query, Scan

__all__ = ["ArrayPoints", "ArrayXYZ", "DatabaseImage", "Dataset", "Query", "Scan"]
