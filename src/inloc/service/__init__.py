"""``inloc serve``: the localization service (FastAPI app, bounded worker, web page) and a way to run it."""
from __future__ import annotations

import contextlib
import socket
import threading
import time
from typing import Iterator

from .app import create_app

__all__ = ["create_app", "serve", "running_server"]


def _uvicorn_config(app, scfg, **kw):
    import uvicorn

    return uvicorn.Config(app, limit_concurrency=scfg.max_connections, log_level=kw.pop("log_level", "info"),
                          timeout_graceful_shutdown=5, **kw)


def serve(app, host: str, port: int, scfg) -> None:
    """Run ``app`` with uvicorn until interrupted (Ctrl-C)."""
    import uvicorn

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
