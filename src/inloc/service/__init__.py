"""``inloc serve``: the localization service (FastAPI app, bounded worker, web page) and a way to run it.

Limits and security (issue 26; all in config section ``serve``): Host header in ``allowed_hosts`` (default:
loopback names and the bind address; 400 otherwise); at most ``max_connections`` connections (over it, the
longest-waiting connection without a request in progress is closed, else 503); request headers within
``header_timeout_s`` (408), at most 16 KiB; body at most ``max_upload_mb`` (413) within ``body_timeout_s``
(408), kept in memory; idle keep-alive ``keep_alive_s``; ``max_waiting`` requests queued behind the running one
(503 at once beyond); images at most ``max_pixels`` (checked on the header, decoded on the worker); recent
results as previews within ``keep_results`` / ``keep_results_mb``; the store read with checked reads and
watched for changes (503 with the reason). Details: ``inloc.service.app`` and ``inloc.service.guard``.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from typing import Iterator

from .app import create_app

__all__ = ["create_app", "serve", "running_server"]


from .guard import uvicorn_config as _uvicorn_config


def serve(app, host: str, port: int, scfg) -> None:
    """Run ``app`` with uvicorn until interrupted (Ctrl-C). A fatal signal (e.g. SIGBUS from a memory-mapped
    file truncated underneath) prints the Python traceback of every thread instead of dying silently. The
    process's GIL switch interval is set to ``serve.switch_interval_ms`` (with ``serve.worker_nice`` on the
    worker: ``/health`` answers in milliseconds while localizations run)."""
    import faulthandler
    import sys

    import uvicorn

    faulthandler.enable()
    sys.setswitchinterval(scfg.switch_interval_ms / 1000)  # the event loop gets the GIL back sooner
    uvicorn.Server(_uvicorn_config(app, scfg, host=host, port=port)).run()


@contextlib.contextmanager
def running_server(app, scfg, host: str = "127.0.0.1", start_timeout_s: float = 30.0) -> Iterator[str]:
    """A real uvicorn server on a free port of ``host`` in a background thread; yields its base URL and
    stops it on exit (tests, benchmarks)."""
    import uvicorn

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(_uvicorn_config(app, scfg, log_level="warning"))
    th = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True, name="uvicorn")
    th.start()
    deadline = time.monotonic() + start_timeout_s
    while not server.started:
        if not th.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        th.join(timeout=15)
        sock.close()
