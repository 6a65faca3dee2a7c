"""The HTTP localization service: a FastAPI app around ONE Localizer (``inloc serve``).

Endpoints: ``POST /localize`` (multipart ``image`` + optional ``intrinsics`` "fx,fy,cx,cy" or the nine numbers
of K, ``floor``, ``name``) -> the pose as JSON; ``GET /health``; ``GET /map``; ``GET /`` the web page;
``GET /results/{id}`` and ``GET /results/{id}/{query|database|rendering}.jpg`` / ``map.png`` for the recent
results (by the id the service issued); ``GET /example.jpg`` serves the image given to ``inloc serve
--example`` (read once at start). No request field or path ever names a file the server opens: the
``intrinsics`` field is numbers only (``query_camera.parse_intrinsics_values``), ``name`` / the upload's file
name only label the answer, ``floor`` must be one of the database's floors, result ids are looked up in memory.

Order of work for ``POST /localize`` (issue 26: admission before work, the event loop never decodes):
1. the connection layer (``guard``): Host header in ``serve.allowed_hosts`` (400), request headers within
   ``serve.header_timeout_s``, body size by Content-Length (413) and arrival within ``serve.body_timeout_s``;
2. the queue admits the request or answers 503 at once (``serve.max_waiting`` behind the running one);
3. the body is read into memory (never spooled to disk) and parsed, and the image header checked
   (``serve.max_pixels``, plausible intrinsics), on a one-thread pool beside the event loop: errors 400;
4. decoding, resizing and localization run on the worker thread, one request at a time; the answer keeps a
   preview of the query (``serve.preview_side``) in the recent-results cache, bounded by ``serve.keep_results``
   and ``serve.keep_results_mb`` (never the full-size pixels).
A store file changed under the running server (``storewatch``) makes requests answer 503 with the reason;
the store is read with checked reads (``serve.checked_store_reads``), so a truncated shard is an error, not
SIGBUS. ``/health`` runs on the event loop and never waits for the worker.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import threading
import time
import uuid
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response

from ..config import Config, ServeConfig
from ..datasets.imageio import decode_rgb
from ..datasets.model import ArrayQuery
from ..datasets.query_camera import image_header, query_camera
from ..errors import InLocError
from . import visuals
from .form import FormError, parse_form
from .guard import BodyLimit, allowed_hosts
from .runner import BoundedRunner, QueueFull
from .storewatch import StoreChanged, StoreWatch

ID_RE = re.compile(r"^[0-9a-f]{32}$")
NAME_RE = re.compile(r"[^A-Za-z0-9._-]")
FIELDS = ("intrinsics", "floor", "name")
BUSY = {"Retry-After": "1"}


@dataclass(frozen=True)
class ResultRef:
    """What the page's images need of a result (not its candidates, matches or pixels)."""

    query: str
    status: str
    pose: Any
    db_name: str | None
    camera: Any


@dataclass
class Entry:
    """One recent result: its JSON answer and small encoded images (the query preview at once, the others
    when the page first asks for them)."""

    result: ResultRef
    payload: dict
    images: dict[str, bytes] = field(default_factory=dict)

    @property
    def nbytes(self) -> int:
        return len(json.dumps(self.payload)) + sum(len(v) for v in self.images.values()) + 1024


class Results:
    """Thread-safe LRU of the last ``keep`` results by id, at most ``max_bytes`` of them in all."""

    def __init__(self, keep: int, max_bytes: int = 32 * 2**20) -> None:
        self.keep, self.max_bytes = max(1, keep), int(max_bytes)
        self._d: OrderedDict[str, Entry] = OrderedDict()
        self._lock = threading.Lock()
        self.nbytes = 0

    def _trim(self) -> None:
        while len(self._d) > 1 and (len(self._d) > self.keep or self.nbytes > self.max_bytes):
            self.nbytes -= self._d.popitem(last=False)[1].nbytes

    def add(self, rid: str, e: Entry) -> None:
        with self._lock:
            self._d[rid] = e
            self.nbytes += e.nbytes
            self._trim()

    def add_image(self, rid: str, kind: str, data: bytes) -> None:
        with self._lock:
            e = self._d.get(rid)
            if e is None or kind in e.images:
                return
            e.images[kind] = data
            self.nbytes += len(data)
            self._trim()

    def get(self, rid: str) -> Entry | None:
        if not ID_RE.match(rid):
            return None
        with self._lock:
            e = self._d.get(rid)
            if e is not None:
                self._d.move_to_end(rid)
            return e

    def __len__(self) -> int:
        return len(self._d)


def result_payload(res, rid: str, floor_of: dict[str, str], camera_source: str, root: str = "") -> dict:
    """The JSON answer of ``POST /localize`` for a ``LocalizationResult`` (server paths under ``root`` in its
    reason are shown as ``<database>``)."""
    best = next((c for c in res.candidates if c.db_name == res.db_name), None)
    pose = res.pose
    reason = res.reason.replace(root, "<database>") if (res.reason and root) else res.reason
    return {
        "id": rid,
        "query": res.query,
        "status": res.status,
        "reason": reason,
        "pose": None
        if pose is None
        else {
            "q_wxyz": [float(v) for v in pose.quaternion],
            "t": [float(v) for v in pose.t],
            "convention": "world->camera: X_cam = R(q) X_world + t; camera x right, y down, z forward",
        },
        "camera_center": None if pose is None else [float(v) for v in pose.center],
        "database_image": res.db_name,
        "floor": floor_of.get(res.db_name) if res.db_name else None,
        "inliers": int(best.n_inliers) if best else 0,
        "inlier_ratio": float(best.inlier_ratio) if best else 0.0,
        "pv_score": float(best.pv_score) if best else 0.0,
        "timings": {k: float(v) for k, v in res.timings.items()},
        "camera": None
        if res.camera is None
        else {
            "fx": res.camera.fx,
            "fy": res.camera.fy,
            "cx": res.camera.cx,
            "cy": res.camera.cy,
            "width": res.camera.width,
            "height": res.camera.height,
            "source": camera_source,
        },
        "images": {
            k: f"/results/{rid}/{k}.{ext}"
            for k, ext in (("query", "jpg"), ("database", "jpg"), ("rendering", "jpg"), ("map", "png"))
        },
    }


@dataclass
class Upload:
    """A checked ``POST /localize`` request, before decoding."""

    name: str
    data: bytes
    width: int
    height: int
    focal_35mm: float | None
    intrinsics: str | None
    floor: str | None
    camera: Any
    camera_source: str


def use_checked_reads(loc) -> None:
    """Make ``loc``'s store read with checks instead of memory maps (``Store.mapped = False``): a shard
    truncated under the running server then gives an error, not SIGBUS. Points already cached from an
    earlier (mapped) read are dropped."""
    store = loc.store
    if not getattr(store, "mapped", False):
        return
    store.mapped = False
    store.close()
    cache = getattr(getattr(loc, "_points", None), "cache", None)  # verify.points.ScanCache: it may hold maps
    if cache is not None and hasattr(cache, "_cache"):
        with cache._lock:
            cache._cache.clear()


LOCALIZE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image"],
                    "properties": {
                        "image": {"type": "string", "format": "binary", "description": "the query photo (JPEG / PNG)"},
                        "intrinsics": {
                            "type": "string",
                            "description": "fx,fy,cx,cy (or the 9 numbers of K) in pixels of this image; numbers only",
                        },
                        "floor": {"type": "string", "description": "restrict retrieval to this floor"},
                        "name": {"type": "string", "description": "query name (default: the file name)"},
                    },
                }
            }
        },
    }
}


def create_app(
    localizer,
    config: Config | str | None = None,
    serve: ServeConfig | None = None,
    example: str | Path | None = None,
    host: str | None = None,
):
    """The ASGI app. ``localizer``: a ``Localizer`` (or anything with its interface, e.g. a test wrapper) or
    a database folder (then a Localizer is made with ``config``). ``serve`` defaults to the localizer's
    ``config.serve``; ``example``: an image file the page offers as an example query (read once, now);
    ``host``: the bind address (default ``serve.host``), accepted in the Host header with the loopback names
    unless ``serve.allowed_hosts`` says otherwise."""
    if isinstance(localizer, (str, Path)):
        from ..localizer import Localizer

        localizer = Localizer(localizer, config)
    loc = localizer
    scfg = serve or loc.config.serve
    if scfg.checked_store_reads:
        use_checked_reads(loc)
    watch = StoreWatch(loc.store.root)
    root = str(loc.store.root)
    floors = sorted({str(f) for f in loc.floors})
    floor_of = {d.name: d.floor for d in loc.db}
    runner = BoundedRunner(scfg.max_waiting, nice=scfg.worker_nice)
    prepare_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inloc-prepare")
    results = Results(scfg.keep_results, int(scfg.keep_results_mb * 2**20))
    example_bytes = Path(example).read_bytes() if example else None
    started = time.time()
    max_bytes = int(scfg.max_upload_mb * 2**20)
    qcfg = loc.config.query_camera

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        yield
        runner.shutdown(wait=False)
        prepare_pool.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(
        title="inloc", description="Indoor visual localization (InLoc) service", version="1", lifespan=lifespan
    )
    from starlette.middleware.trustedhost import TrustedHostMiddleware

    app.add_middleware(
        BodyLimit,
        max_bytes=max_bytes + 64 * 1024,  # + room for the form fields
        timeout_s=scfg.body_timeout_s,
    )
    app.add_middleware(
        TrustedHostMiddleware, allowed_hosts=allowed_hosts(scfg.allowed_hosts, host or scfg.host), www_redirect=False
    )  # outermost: a foreign Host header is refused before anything else
    app.state.localizer, app.state.runner, app.state.results, app.state.watch = loc, runner, results, watch

    def busy(e: Exception) -> HTTPException:
        return HTTPException(503, f"server busy: {e}; retry later", headers=BUSY)

    async def on_worker(fn, slot=None):
        """``fn()`` on the worker thread (through an admission ``slot`` already taken, else one taken now);
        StoreChanged -> 503, InLocError -> 400."""
        try:
            fut = slot.submit(fn) if slot is not None else runner.submit(fn)
        except QueueFull as e:
            raise busy(e)
        try:
            return await asyncio.wrap_future(fut)
        except StoreChanged as e:
            raise HTTPException(503, str(e))
        except InLocError as e:
            raise HTTPException(400, str(e).replace(root, "<database>"))

    def prepare(body: bytes, content_type: str | None) -> Upload:
        """Parse the form and check the image header and fields (the prepare thread: no decoding here)."""
        try:
            fields, files = parse_form(body, content_type)
        except FormError as e:
            raise HTTPException(e.status, str(e))
        if "image" not in files:
            raise HTTPException(422, "missing form field 'image' (the query photo, a file field)")
        fname, data = files["image"]
        vals = {k: (fields.get(k) or "").strip() or None for k in FIELDS}
        qname = NAME_RE.sub("_", (vals["name"] or fname or "query"))[:200] or "query"
        floor = vals["floor"]
        if floor is not None and floor not in floors:
            shown = repr(floor) if len(floor) <= 60 else repr(floor[:60]) + "..."
            raise HTTPException(400, f"unknown floor {shown}; this database has {floors}")
        if len(data) > max_bytes:
            raise HTTPException(413, f"image of {len(data)} bytes exceeds the limit of {max_bytes}")
        try:
            w, h, f35 = image_header(data, qname)
            if w * h > scfg.max_pixels:
                raise InLocError(f"image is {w}x{h}, above the limit of {scfg.max_pixels} pixels", qname)
            cam, src = query_camera(w, h, vals["intrinsics"], f35, qcfg, allow_files=False)
        except InLocError as e:
            raise HTTPException(400, str(e))
        return Upload(qname, data, w, h, f35, vals["intrinsics"], floor, cam, src)

    @app.get("/", response_class=HTMLResponse)
    def page() -> str:
        return resources.files("inloc.service").joinpath("static/index.html").read_text()

    @app.get("/health")
    async def health() -> dict:  # on the event loop: never behind the worker or a thread pool
        return {
            "status": "ok" if watch.problem is None else "degraded",
            "uptime_s": round(time.time() - started, 3),
            "queue": {"pending": runner.pending, "capacity": runner.capacity, "max_waiting": scfg.max_waiting},
            "database": {"ok": watch.problem is None, "problem": watch.problem},
            "results_kept": {"n": len(results), "mb": round(results.nbytes / 2**20, 3)},
        }

    @app.get("/map")
    def map_info() -> dict:
        build = {}
        try:
            build = dict(loc.store.read_json(loc.store.root / "build.json"))
            build["completed"] = loc.store.complete_path.read_text().strip()
        except (InLocError, OSError):
            pass
        return {
            "database": loc.store.root.name,
            "n_images": len(loc.db),
            "floors": [{"name": f, "n_images": sum(d.floor == f for d in loc.db)} for f in floors],
            "preset": loc.config.name,
            "retrieval": loc.config.retrieval.method,
            "dense": loc.config.dense.kind,
            "densepv": bool(loc.config.pv.enabled),
            "acceptance": bool(loc.config.acceptance.enabled),
            "build": build,
            "example": example_bytes is not None,
            "limits": {
                "max_upload_mb": scfg.max_upload_mb,
                "max_pixels": scfg.max_pixels,
                "max_waiting": scfg.max_waiting,
                "max_connections": scfg.max_connections,
                "header_timeout_s": scfg.header_timeout_s,
                "body_timeout_s": scfg.body_timeout_s,
            },
        }

    @app.get("/example.jpg")
    def example_image() -> Response:
        if example_bytes is None:
            raise HTTPException(404, "no example image (start the server with --example IMAGE)")
        return Response(example_bytes, media_type="image/jpeg")

    @app.post("/localize", openapi_extra=LOCALIZE_BODY)
    async def localize(request: Request) -> dict:
        from starlette.requests import ClientDisconnect

        t0 = time.perf_counter()
        try:
            slot = runner.reserve()  # admission first: nothing is read, parsed or decoded for a refused request
        except QueueFull as e:
            try:
                async for _ in request.stream():  # drain (not kept) so the client reads the 503, not a reset
                    pass
            except ClientDisconnect:
                pass
            raise busy(e)
        try:
            try:
                body = await request.body()
            except ClientDisconnect:
                return Response(status_code=400)
            loop = asyncio.get_running_loop()
            up = await loop.run_in_executor(prepare_pool, prepare, body, request.headers.get("content-type"))
            del body
        except BaseException:
            slot.release()
            raise
        t_prep = time.perf_counter() - t0
        t_sub = time.perf_counter()

        def job():
            t_start = time.perf_counter()
            watch.check()
            rgb = decode_rgb(up.data, up.name)
            cam, src = up.camera, up.camera_source
            if (rgb.shape[1], rgb.shape[0]) != (up.width, up.height):  # orientation handled differently: the pixels
                cam, src = query_camera(
                    rgb.shape[1], rgb.shape[0], up.intrinsics, up.focal_35mm, qcfg, allow_files=False
                )
            t_dec = time.perf_counter() - t_start
            res = loc.localize(ArrayQuery(up.name, Path(up.name), cam, rgb=rgb), up.floor)
            watch.check()  # changed while localizing: no answer from a damaged store
            jpeg = visuals.encode_jpeg(visuals.preview(rgb, scfg.preview_side))
            return res, src, jpeg, t_start, t_dec

        res, src, jpeg, t_start, t_dec = await on_worker(job, slot)
        rid = uuid.uuid4().hex
        payload = result_payload(res, rid, floor_of, src, root)
        payload["timings"]["request_decode"] = t_prep + t_dec
        payload["timings"]["queue_wait"] = t_start - t_sub
        payload["timings"]["server_total"] = time.perf_counter() - t0
        ref = ResultRef(res.query, res.status, res.pose, res.db_name, res.camera)
        results.add(rid, Entry(ref, payload, {"query.jpg": jpeg}))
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
        r = e.result
        makers = {
            "database.jpg": lambda: visuals.encode_jpeg(
                visuals.preview(visuals.database_image(loc, r), scfg.preview_side)
            ),
            "rendering.jpg": lambda: visuals.encode_jpeg(visuals.preview(visuals.rendering(loc, r), scfg.preview_side)),
            "map.png": lambda: visuals.floor_map(
                loc,
                e.payload["floor"] or "",
                r.pose,
                f"{r.query} ({r.status})",
                scfg.map_points,
                scfg.map_height_band_m,
            ),
        }
        if kind not in makers and kind != "query.jpg":
            raise HTTPException(404, f"unknown image {kind[:40]!r}; one of {sorted([*makers, 'query.jpg'])}")
        data = e.images.get(kind)
        if data is None:

            def make():
                watch.check()
                return makers[kind]()

            try:
                data = await on_worker(make)
            except KeyError as err:
                raise HTTPException(404, str(err.args[0]) if err.args else "not available")
            results.add_image(rid, kind, data)
        return Response(
            data,
            media_type="image/png" if kind.endswith(".png") else "image/jpeg",
            headers={"Cache-Control": "no-store"},
        )

    @app.exception_handler(StoreChanged)
    async def store_changed(_request, exc: StoreChanged):
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.exception_handler(InLocError)
    async def inloc_error(_request, exc: InLocError):
        return JSONResponse({"detail": str(exc).replace(root, "<database>")}, status_code=400)

    return app
