"""Dataset readers/writers and the in-memory model; ``load_queries`` turns a path into queries."""

from .model import ArrayPoints, ArrayXYZ, DatabaseImage, Dataset, Query, Scan
from .queries import load_queries

__all__ = ["ArrayPoints", "ArrayXYZ", "DatabaseImage", "Dataset", "Query", "Scan", "load_queries"]
