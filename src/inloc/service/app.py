"""The HTTP localization service: a FastAPI app around ONE Localizer (``inloc serve``).

Endpoints: ``POST /localize`` (multipart ``image`` + optional ``intrinsics`` "fx,fy,cx,cy", ``floor``,
``name``) -> the pose as JSON; ``GET /health``; ``GET /map``; ``GET /`` the web page; ``GET /results/{id}``
and ``GET /results/{id}/{query|database|rendering}.jpg`` / ``map.png`` for the recent results (by the id
the service issued; no client-chosen path ever reaches the file system). ``GET /example.jpg`` serves the
image given to ``inloc serve --example`` (the page's "try the example" button).

Robustness: the request body is capped (``serve.max_upload_mb``, 413) before it is read; the image header
is checked (``serve.max_pixels``) before decoding; uploads stay in memory; bad images, intrinsics or floors
answer 400 with the reason; localizations run one at a time on one worker thread behind a bounded queue
(``serve.max_waiting``): a full queue answers 503 at once.
"""
from __future__ import annotations

import asyncio
import contextlib
import re
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI, File, Form, HTTPException, UploadFile
from fastapi.responses import HTMLResponse, JSONResponse, Response

from ..config import Config, ServeConfig
from ..datasets.imageio import decode_rgb
from ..datasets.model import ArrayQuery
from ..datasets.query_camera import image_header, query_camera
from ..errors import InLocError
from . import visuals
from .runner import BoundedRunner, QueueFull

ID_RE = re.compile(r"^[0-9a-f]{32}$")
NAME_RE = re.compile(r"[^A-Za-z0-9._-]")


@dataclass
class Entry:
    """One recent result, kept for the page's image endpoints."""

    result: Any
    rgb: np.ndarray
    payload: dict
    images: dict[str, bytes] = field(default_factory=dict)


class Results:
    """Thread-safe LRU of the last ``keep`` results by id."""

    def __init__(self, keep: int) -> None:
        self.keep, self._d, self._lock = max(1, keep), OrderedDict(), threading.Lock()

    def add(self, rid: str, e: Entry) -> None:
        with self._lock:
            self._d[rid] = e
            while len(self._d) > self.keep:
                self._d.popitem(last=False)

    def get(self, rid: str) -> Entry | None:
        if not ID_RE.match(rid):
            return None
        with self._lock:
            return self._d.get(rid)


def result_payload(res, rid: str, floor_of: dict[str, str], camera_source: str) -> dict:
    """The JSON answer of ``POST /localize`` for a ``LocalizationResult``."""
    best = next((c for c in res.candidates if c.db_name == res.db_name), None)
    pose = res.pose
    return {
        "id": rid,
        "query": res.query,
        "status": res.status,
        "reason": res.reason,
        "pose": None if pose is None else {
            "q_wxyz": [float(v) for v in pose.quaternion], "t": [float(v) for v in pose.t],
            "convention": "world->camera: X_cam = R(q) X_world + t; camera x right, y down, z forward"},
        "camera_center": None if pose is None else [float(v) for v in pose.center],
        "database_image": res.db_name,
        "floor": floor_of.get(res.db_name) if res.db_name else None,
        "inliers": int(best.n_inliers) if best else 0,
        "inlier_ratio": float(best.inlier_ratio) if best else 0.0,
        "pv_score": float(best.pv_score) if best else 0.0,
        "timings": {k: float(v) for k, v in res.timings.items()},
        "camera": None if res.camera is None else {
            "fx": res.camera.fx, "fy": res.camera.fy, "cx": res.camera.cx, "cy": res.camera.cy,
            "width": res.camera.width, "height": res.camera.height, "source": camera_source},
        "images": {k: f"/results/{rid}/{k}.{ext}" for k, ext in
                   (("query", "jpg"), ("database", "jpg"), ("rendering", "jpg"), ("map", "png"))},
    }


class BodyLimit:
    """ASGI middleware: answer 413 when a request body exceeds ``max_bytes``, before any of it is parsed: by
    Content-Length at once, or for a chunked body (no length) by reading it, at most ``max_bytes``, first."""

    def __init__(self, app, max_bytes: int) -> None:
        self.app, self.max_bytes = app, int(max_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        cl = headers.get(b"content-length")
        if cl is not None:
            try:
                n = int(cl)
            except ValueError:
                return await _plain(send, 400, "bad Content-Length")
            if n > self.max_bytes:
                return await _plain(send, 413, f"request body of {n} bytes exceeds the limit of {self.max_bytes}")
            return await self.app(scope, receive, send)
        if scope.get("method") in ("GET", "HEAD"):
            return await self.app(scope, receive, send)
        chunks, seen = [], 0
        while True:  # chunked: buffer (bounded by the limit), then replay to the app
            msg = await receive()
            if msg["type"] != "http.request":
                return
            seen += len(msg.get("body", b""))
            if seen > self.max_bytes:
                return await _plain(send, 413, f"request body exceeds the limit of {self.max_bytes} bytes")
            chunks.append(msg.get("body", b""))
            if not msg.get("more_body"):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay():
            nonlocal replayed
            if replayed:
                return await receive()  # the disconnect, when it comes
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)


async def _plain(send, status: int, text: str) -> None:
    import json

    body = json.dumps({"detail": text}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def create_app(localizer, config: Config | str | None = None, serve: ServeConfig | None = None,
               example: str | Path | None = None):
    """The ASGI app. ``localizer``: a ``Localizer`` (or anything with its interface, e.g. a test wrapper) or
    a database folder (then a Localizer is made with ``config``). ``serve`` defaults to the localizer's
    ``config.serve``; ``example``: an image file the page offers as an example query (read once, now)."""
    if isinstance(localizer, (str, Path)):
        from ..localizer import Localizer

        localizer = Localizer(localizer, config)
    loc = localizer
    scfg = serve or loc.config.serve
    floors = sorted({str(f) for f in loc.floors})
    floor_of = {d.name: d.floor for d in loc.db}
    runner = BoundedRunner(scfg.max_waiting)
    results = Results(scfg.keep_results)
    example_bytes = Path(example).read_bytes() if example else None
    started = time.time()
    max_bytes = int(scfg.max_upload_mb * 2**20)

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        yield
        runner.shutdown(wait=False)

    app = FastAPI(title="inloc", description="Indoor visual localization (InLoc) service", version="1",
                  lifespan=lifespan)
    app.add_middleware(BodyLimit, max_bytes=max_bytes + 64 * 1024)  # + room for the form fields
    app.state.localizer, app.state.runner, app.state.results = loc, runner, results

    async def run_job(fn, *args):
        try:
            fut = runner.submit(fn, *args)
        except QueueFull as e:
            raise HTTPException(503, f"server busy: {e}; retry later", headers={"Retry-After": "1"})
        return await asyncio.wrap_future(fut)

    @app.get("/", response_class=HTMLResponse)
    def page() -> str:
        return resources.files("inloc.service").joinpath("static/index.html").read_text()

    @app.get("/health")
    def health() -> dict:
        return {"status": "ok", "uptime_s": round(time.time() - started, 3),
                "queue": {"pending": runner.pending, "capacity": runner.capacity, "max_waiting": scfg.max_waiting}}

    @app.get("/map")
    def map_info() -> dict:
        build = {}
        try:
            build = dict(loc.store.read_json(loc.store.root / "build.json"))
            build["completed"] = loc.store.complete_path.read_text().strip()
        except (InLocError, OSError):
            pass
        return {"database": loc.store.root.name, "n_images": len(loc.db),
                "floors": [{"name": f, "n_images": sum(d.floor == f for d in loc.db)} for f in floors],
                "preset": loc.config.name, "retrieval": loc.config.retrieval.method, "dense": loc.config.dense.kind,
                "densepv": bool(loc.config.pv.enabled), "acceptance": bool(loc.config.acceptance.enabled),
                "build": build, "example": example_bytes is not None,
                "limits": {"max_upload_mb": scfg.max_upload_mb, "max_pixels": scfg.max_pixels,
                           "max_waiting": scfg.max_waiting}}

    @app.get("/example.jpg")
    def example_image() -> Response:
        if example_bytes is None:
            raise HTTPException(404, "no example image (start the server with --example IMAGE)")
        return Response(example_bytes, media_type="image/jpeg")

    @app.post("/localize")
    async def localize(image: UploadFile = File(..., description="the query photo (JPEG / PNG)"),
                       intrinsics: str | None = Form(None, description="fx,fy,cx,cy in pixels of this image"),
                       floor: str | None = Form(None, description="restrict retrieval to this floor"),
                       name: str | None = Form(None, description="query name (default: the file name)")) -> dict:
        t0 = time.perf_counter()
        data = await image.read()
        if len(data) > max_bytes:
            raise HTTPException(413, f"image of {len(data)} bytes exceeds the limit of {max_bytes}")
        qname = NAME_RE.sub("_", (name or image.filename or "query"))[:200] or "query"
        if floor is not None and floor.strip() == "":
            floor = None
        if floor is not None and floor not in floors:
            raise HTTPException(400, f"unknown floor {floor!r}; this database has {floors}")
        try:
            w, h, f35 = image_header(data, qname)
            if w * h > scfg.max_pixels:
                raise InLocError(f"image is {w}x{h}, above the limit of {scfg.max_pixels} pixels", qname)
            rgb = decode_rgb(data, qname)
            if (rgb.shape[1], rgb.shape[0]) != (w, h):  # orientation handled differently: trust the pixels
                w, h = rgb.shape[1], rgb.shape[0]
            cam, src = query_camera(w, h, intrinsics, f35, loc.config.query_camera)
        except InLocError as e:
            raise HTTPException(400, str(e))
        query = ArrayQuery(qname, Path(qname), cam, rgb=rgb)
        t_in = time.perf_counter() - t0
        t_sub = time.perf_counter()

        def job():
            t_start = time.perf_counter()
            res = loc.localize(query, floor)
            return res, t_start

        res, t_start = await run_job(job)
        rid = uuid.uuid4().hex
        payload = result_payload(res, rid, floor_of, src)
        payload["timings"]["request_decode"] = t_in
        payload["timings"]["queue_wait"] = t_start - t_sub
        payload["timings"]["server_total"] = time.perf_counter() - t0
        results.add(rid, Entry(res, rgb, payload))
        return payload

    @app.get("/results/{rid}")
    def result_json(rid: str) -> dict:
        e = results.get(rid)
        if e is None:
            raise HTTPException(404, "no such result (ids are kept for the last results only)")
        return e.payload

    @app.get("/results/{rid}/{kind}")
    async def result_image(rid: str, kind: str) -> Response:
        e = results.get(rid)
        if e is None:
            raise HTTPException(404, "no such result (ids are kept for the last results only)")
        makers = {
            "query.jpg": lambda: visuals.encode_jpeg(visuals.preview(e.rgb, scfg.preview_side)),
            "database.jpg": lambda: visuals.encode_jpeg(visuals.preview(visuals.database_image(loc, e.result),
                                                                        scfg.preview_side)),
            "rendering.jpg": lambda: visuals.encode_jpeg(visuals.preview(visuals.rendering(loc, e.result),
                                                                         scfg.preview_side)),
            "map.png": lambda: visuals.floor_map(loc, e.payload["floor"] or "", e.result.pose,
                                                 f"{e.result.query} ({e.result.status})", scfg.map_points,
                                                 scfg.map_height_band_m),
        }
        if kind not in makers:
            raise HTTPException(404, f"unknown image {kind!r}; one of {sorted(makers)}")
        if kind not in e.images:
            try:
                e.images[kind] = await run_job(makers[kind])
            except KeyError as err:
                raise HTTPException(404, str(err.args[0]) if err.args else "not available")
        return Response(e.images[kind], media_type="image/png" if kind.endswith(".png") else "image/jpeg",
                        headers={"Cache-Control": "no-store"})

    @app.exception_handler(InLocError)
    async def inloc_error(_request, exc: InLocError):
        return JSONResponse({"detail": str(exc)}, status_code=400)

    return app
