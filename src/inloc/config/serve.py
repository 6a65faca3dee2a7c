"""``inloc serve`` settings (``cfg.serve``): the HTTP service's limits, not the pipeline's."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ServeConfig:
    """``inloc serve``: the HTTP localization service (``inloc.service``)."""

    host: str = "127.0.0.1"       # address to listen on
    port: int = 8000              # TCP port
    max_waiting: int = 4          # requests queued behind the one being localized; more -> 503 at once
    max_upload_mb: float = 20.0   # request body limit (MB; 413 above)
    max_pixels: int = 40_000_000  # decoded image size limit (checked on the header, before decoding)
    keep_results: int = 32        # recent results whose images the page can fetch (LRU)
    max_connections: int = 64     # uvicorn limit_concurrency: open connections beyond this get 503
    map_points: int = 30_000      # points drawn on the top-down floor map
    map_height_band_m: float = 1.0  # ... those within this height of the database cameras (m)
    preview_side: int = 640       # long side (px) of the images served to the page
