"""``inloc serve`` settings (``cfg.serve``): the HTTP service's limits, not the pipeline's."""

from __future__ import annotations

from dataclasses import dataclass

from ..configcheck import NonNegInt, PosFloat


@dataclass
class ServeConfig:
    """``inloc serve``: the HTTP localization service (``inloc.service``)."""

    host: str = "127.0.0.1"  # address to listen on
    port: int = 8000  # TCP port
    max_waiting: int = 4  # requests queued behind the one being localized; more -> 503 at once
    max_upload_mb: float = 20.0  # request body limit (MB; 413 above)
    max_pixels: int = 40_000_000  # decoded image size limit (checked on the header, before decoding)
    keep_results: int = 32  # recent results whose images the page can fetch (LRU)
    max_connections: int = 64  # open connections; beyond it the longest-idle one is closed, else 503
    map_points: int = 30_000  # points drawn on the top-down floor map
    map_height_band_m: float = 1.0  # ... those within this height of the database cameras (m)
    preview_side: int = 640  # long side (px) of the images served to the page
    allowed_hosts: tuple[str, ...] = ()  # accepted Host headers (others: 400); empty: loopback names + bind address
    keep_results_mb: PosFloat = 32.0  # recent results' previews kept for the page (MB, LRU)
    header_timeout_s: PosFloat = 10.0  # request headers must be complete within this (s), else 408 and close
    body_timeout_s: PosFloat = 60.0  # a request body must arrive within this after its headers (s; 408)
    keep_alive_s: PosFloat = 5.0  # idle keep-alive connections are closed after this (s)
    checked_store_reads: bool = True  # checked reads, not memory maps: a truncated shard is an error, not SIGBUS
    worker_nice: NonNegInt = 10  # the worker thread runs this much nicer than the event loop (Linux)
    switch_interval_ms: PosFloat = 1.0  # the service's GIL switch interval (ms; Python's default: 5)
