"""`inloc serve` under attack (issue 26): no request opens a file it names, Host checking, admission before
decoding, bounded result cache, uploads in memory, slow clients cut off, plausible intrinsics, a store
changed under the running server. Real uvicorn servers on free loopback ports; bounded waits."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")
pytest.importorskip("fastapi")

from inloc.config import QueryCameraConfig, ServeConfig  # noqa: E402
from inloc.datasets.inloc_layout import read_inloc_layout  # noqa: E402
from inloc.datasets.query_camera import camera_for_file, image_header, query_camera  # noqa: E402
from inloc.errors import InLocError  # noqa: E402
from inloc.localizer import LocalizationResult, Localizer  # noqa: E402
from inloc.service import create_app, running_server  # noqa: E402

WAIT_S = 60

# --------------------------------------------------------------------------- every file the process opens
_OPENED: list[str] | None = None


def _audit(event, args):
    if _OPENED is not None and event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
        _OPENED.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)


class _Opens:
    """Records the paths opened (``open`` audit events, any thread) inside the block."""

    def __enter__(self):
        global _OPENED
        _OPENED = []
        return self

    def __exit__(self, *exc):
        global _OPENED
        self.paths, _OPENED = list(_OPENED or []), None


class _Fast:
    """The Localizer's interface with an instant ``localize`` (the request handling is under test)."""

    def __init__(self, loc, entered: threading.Event | None = None, release: threading.Event | None = None):
        self._loc, self.entered, self.release, self.calls = loc, entered, release, 0

    def __getattr__(self, name):
        return getattr(self._loc, name)

    def localize(self, query, floor=None):
        self.calls += 1
        if self.entered is not None:
            self.entered.set()
        if self.release is not None:
            self.release.wait(WAIT_S)
        return LocalizationResult(query.name, "failed", reason="test localizer", camera=query.camera)


@pytest.fixture(scope="module")
def loc(tiny_db):
    return Localizer(tiny_db)


@pytest.fixture(scope="module")
def jpeg(tiny_building) -> bytes:
    return read_inloc_layout(tiny_building).queries[0].image_path.read_bytes()


def _png(w: int, h: int) -> bytes:
    import cv2

    return cv2.imencode(".png", np.zeros((h, w, 3), np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, 9])[1].tobytes()


# --------------------------------------------------------------------------- 1. no file named by a request
def test_no_request_field_opens_a_file(loc, jpeg, tmp_path):
    secret = tmp_path / "SECRET-passwd"
    secret.write_text("root:x:0:0:root:/root:/bin/bash\n")
    numeric = tmp_path / "SECRET-K.txt"
    np.savetxt(numeric, [[300, 0, 160], [0, 300, 120], [0, 0, 1]])
    missing = tmp_path / "SECRET-missing.txt"
    fast = _Fast(loc)
    scfg = ServeConfig()
    with running_server(create_app(fast, serve=scfg), scfg) as url, _Opens() as opens:
        answers = []
        for p in (secret, numeric, missing, "/etc/passwd", "/proc/self/environ"):
            for field in ("intrinsics", "floor", "name", "image-filename", "extra"):
                form = {} if field in ("image-filename", "extra") else {field: str(p)}
                if field == "extra":
                    form = {"path": str(p), "file": str(p)}
                fname = str(p) if field == "image-filename" else "q.jpg"
                r = httpx.post(f"{url}/localize", files={"image": (fname, jpeg)}, data=form, timeout=WAIT_S)
                answers.append((field, str(p), r.status_code, r.text))
            for path in (f"/results/{p}", f"/results/x/{p}", f"/{p}", f"/example.jpg?path={p}"):
                r = httpx.get(url + path, timeout=WAIT_S)
                answers.append(("GET", path, r.status_code, r.text))
    assert not [o for o in opens.paths if "SECRET" in o or o in ("/etc/passwd", "/proc/self/environ")], opens.paths
    for field, p, code, text in answers:
        assert "root:x" not in text and "no such" not in text.lower() and "PATH=" not in text, (field, p, text)
        if field == "intrinsics":  # numbers only: a path is a syntax error, whether the file exists or not
            assert code == 400 and "expected four numbers" in text, (p, text)
        if field == "floor":
            assert code == 400 and "unknown floor" in text
        if field in ("name", "image-filename", "extra"):
            assert code == 200, (field, text)
        if field == "GET":
            assert code == 404, (p, text)
    assert fast.calls == 5 * 3  # name, file name and extra fields only label / are ignored


def test_intrinsics_numbers_four_or_nine(loc, jpeg):
    w, h, _ = image_header(jpeg)
    fast = _Fast(loc)
    scfg = ServeConfig()
    with running_server(create_app(fast, serve=scfg), scfg) as url:

        def post(intr):
            return httpx.post(
                f"{url}/localize", files={"image": ("q.jpg", jpeg)}, data={"intrinsics": intr}, timeout=WAIT_S
            )

        f, cx, cy = 0.8 * w, w / 2, h / 2
        r = post(f"{f} 0 {cx}; 0 {f} {cy}; 0 0 1")
        assert r.status_code == 200 and r.json()["camera"]["source"] == "given"
        assert r.json()["camera"]["fx"] == pytest.approx(f) and r.json()["camera"]["cx"] == pytest.approx(cx)
        assert post(f"{f},{f},{cx},{cy}").status_code == 200
        for bad, why in (
            (f"{f},{f},{cx}", "expected four numbers"),
            ("nan,1,2,3", "NaN"),
            (f"{f} 1 {cx} 0 {f} {cy} 0 0 1", "no skew"),
            ("x" * 5000, "characters"),
        ):
            r = post(bad)
            assert r.status_code == 400 and why in r.json()["detail"] and len(r.text) < 600, (bad, r.text)


def test_host_header_is_checked(loc):
    scfg = ServeConfig()
    with running_server(create_app(_Fast(loc), serve=scfg), scfg) as url:
        port = url.rsplit(":", 1)[1]
        for host, code in (
            ("evil.example", 400),
            (f"evil.example:{port}", 400),
            (f"127.0.0.1:{port}", 200),
            (f"localhost:{port}", 200),
            ("localhost", 200),
            ("[::1]:1", 200),
            ("127.0.0.2", 400),
        ):
            r = httpx.get(f"{url}/health", headers={"host": host}, timeout=WAIT_S)
            assert r.status_code == code, (host, r.text)
    scfg = ServeConfig(allowed_hosts=("inloc.lan",))
    with running_server(create_app(_Fast(loc), serve=scfg), scfg) as url:
        assert httpx.get(f"{url}/health", headers={"host": "inloc.lan"}, timeout=WAIT_S).status_code == 200
        assert httpx.get(f"{url}/health", timeout=WAIT_S).status_code == 400  # 127.0.0.1 not listed


# --------------------------------------------------------------------------- 2. admission before work
def test_png_header_is_read_without_decoding():
    bomb = _png(6000, 6000)  # ~100 KB, 36 Mpixels
    t = time.perf_counter()
    assert image_header(bomb)[:2] == (6000, 6000)
    assert time.perf_counter() - t < 0.3  # getexif() decoded the whole PNG (~0.8 s)


def test_full_queue_refuses_a_pixel_bomb_without_decoding_it(loc, jpeg):
    entered, release = threading.Event(), threading.Event()
    blocked = _Fast(loc, entered, release)
    scfg = ServeConfig(max_waiting=0)
    bomb = _png(6000, 6000)
    with running_server(create_app(blocked, serve=scfg), scfg) as url:
        th = threading.Thread(
            target=lambda: httpx.post(f"{url}/localize", files={"image": ("a.jpg", jpeg)}, timeout=WAIT_S)
        )
        th.start()
        assert entered.wait(WAIT_S)
        t = time.perf_counter()
        r = httpx.post(f"{url}/localize", files={"image": ("bomb.png", bomb)}, timeout=WAIT_S)
        dt = time.perf_counter() - t
        release.set()
        th.join(WAIT_S)
    assert r.status_code == 503 and r.headers["retry-after"] == "1"
    assert dt < 0.5, dt  # header + decode (~2 s) used to run before the queue was asked


def test_health_answers_while_pixel_bombs_are_decoded(loc):
    scfg = ServeConfig(max_waiting=2, keep_results_mb=1.0)
    bomb = _png(6000, 6000)
    app = create_app(_Fast(loc), serve=scfg)
    with running_server(app, scfg) as url:
        codes, lat = [], []

        def post():
            codes.append(httpx.post(f"{url}/localize", files={"image": ("bomb.png", bomb)}, timeout=WAIT_S).status_code)

        ths = [threading.Thread(target=post) for _ in range(4)]
        for th in ths:
            th.start()
        with httpx.Client(timeout=WAIT_S) as c:
            t_end = time.monotonic() + 2.5
            while time.monotonic() < t_end:
                t = time.perf_counter()
                assert c.get(f"{url}/health").status_code == 200
                lat.append(time.perf_counter() - t)
                time.sleep(0.02)
        for th in ths:
            th.join(WAIT_S)
        h = httpx.get(f"{url}/health", timeout=WAIT_S).json()
    assert max(lat) < 0.5, max(lat)  # decoding ran on the event loop: /health waited 1.2-1.7 s per bomb
    assert sorted(codes)[0] == 200 and set(codes) <= {200, 503}
    # the recent-results cache keeps previews, not 108 MB of pixels per result
    assert h["results_kept"]["n"] >= 1 and h["results_kept"]["mb"] < 1.0
    for e in app.state.results._d.values():
        assert not any(isinstance(v, np.ndarray) for v in vars(e).values())
        assert all(isinstance(v, bytes) for v in e.images.values())


def test_results_cache_is_bounded_in_bytes():
    from inloc.service.app import Entry, ResultRef, Results

    res = Results(keep=100, max_bytes=200_000)
    ref = ResultRef("q", "failed", None, None, None)
    for i in range(20):
        res.add(f"{i:032x}", Entry(ref, {"id": i}, {"query.jpg": b"x" * 50_000}))
    assert res.nbytes <= 200_000 and len(res) == 3 and res.get(f"{19:032x}") is not None
    res.add_image(f"{19:032x}", "map.png", b"y" * 100_000)
    assert res.nbytes <= 200_000 and res.get(f"{19:032x}").images["map.png"]


def test_uploads_stay_in_memory(loc):
    import cv2

    rng = np.random.default_rng(0)  # random pixels: a PNG of several MB (python-multipart spooled > 1 MB to disk)
    big = cv2.imencode(".png", rng.integers(0, 255, (1200, 1200, 3), dtype=np.uint8))[1].tobytes()
    assert len(big) > 2 * 2**20
    scfg = ServeConfig()
    tmp = os.path.realpath(tempfile.gettempdir())
    with running_server(create_app(_Fast(loc), serve=scfg), scfg) as url, _Opens() as opens:
        r = httpx.post(f"{url}/localize", files={"image": ("big.png", big)}, timeout=WAIT_S)
    assert r.status_code == 200, r.text
    spooled = [p for p in opens.paths if os.path.realpath(p).startswith(tmp + os.sep) or p == tmp]
    assert not spooled, spooled


# --------------------------------------------------------------------------- 3. slow clients
def test_slow_clients_are_cut_off_and_cannot_hold_the_server(loc):
    scfg = ServeConfig(max_connections=8, header_timeout_s=1.5, body_timeout_s=1.5)
    with running_server(create_app(_Fast(loc), serve=scfg), scfg) as url:
        host, port = url[len("http://") :].split(":")
        slow = []
        for _ in range(12):  # more slow clients than connections allowed
            s = socket.create_connection((host, int(port)), timeout=WAIT_S)
            s.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
            slow.append(s)
        time.sleep(0.2)
        t = time.perf_counter()
        r = httpx.get(f"{url}/health", timeout=WAIT_S)  # uvicorn's limit_concurrency answered 503 here
        assert r.status_code == 200 and time.perf_counter() - t < 0.5
        # slow headers: closed after header_timeout_s (408) or evicted (503) to make room
        t_end = time.monotonic() + 10
        for s in slow:
            s.settimeout(max(0.1, t_end - time.monotonic()))
            got = b""
            try:
                while True:
                    b = s.recv(4096)
                    if not b:
                        break
                    got += b
            except ConnectionResetError:  # closed with its unread bytes: the kernel may reset instead of FIN
                got = got or b"reset"
            except socket.timeout:
                pytest.fail("a slow client was not cut off")
            assert got.startswith((b"HTTP/1.1 408", b"HTTP/1.1 503", b"reset")), got
            s.close()
        # a body that never completes: 408 after body_timeout_s
        s = socket.create_connection((host, int(port)), timeout=WAIT_S)
        s.sendall(
            b"POST /localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: multipart/form-data; boundary=b\r\n"
            b"Content-Length: 100000\r\n\r\n--b\r\n"
        )
        t = time.perf_counter()
        got = s.recv(4096)
        assert got.startswith(b"HTTP/1.1 408") and 1.0 < time.perf_counter() - t < 5, got
        s.close()
        assert httpx.get(f"{url}/health", timeout=WAIT_S).json()["queue"]["pending"] == 0


# --------------------------------------------------------------------------- 4. plausible intrinsics
def test_intrinsics_plausibility_shared_by_cli_and_service(loc, jpeg, tmp_path):
    with pytest.raises(InLocError, match="field of view"):
        query_camera(400, 300, "1e9,1e9,200,150")
    with pytest.raises(InLocError, match="field of view"):
        query_camera(400, 300, "0.5,0.5,200,150")
    with pytest.raises(InLocError, match="fx / fy"):
        query_camera(400, 300, "300,900,200,150")
    with pytest.raises(InLocError, match="max_fov_deg"):
        query_camera(400, 300, "150,150,200,150", cfg=QueryCameraConfig(max_fov_deg=90))
    assert query_camera(400, 300, "300,300,200,150")[1] == "given"
    # EXIF nonsense is ignored (default camera), not trusted
    assert query_camera(400, 300, None, 1e6)[1] == "default"
    p = tmp_path / "q.jpg"
    p.write_bytes(jpeg)
    with pytest.raises(InLocError, match="field of view"):  # the CLI's rule for query files
        camera_for_file(p, "1e9,1e9,10,10")
    scfg = ServeConfig()
    with running_server(create_app(_Fast(loc), serve=scfg), scfg) as url:
        w, h, _ = image_header(jpeg)
        r = httpx.post(
            f"{url}/localize",
            files={"image": ("q.jpg", jpeg)},
            data={"intrinsics": f"1e9,1e9,{w / 2},{h / 2}"},
            timeout=WAIT_S,
        )
        assert r.status_code == 400 and "field of view" in r.json()["detail"]


def test_cli_layout_queries_use_the_plausibility_check(tiny_building, tiny_db, tmp_path):
    from inloc.cli import main

    rc = main(
        [
            "localize",
            str(tiny_db),
            "--queries",
            str(tiny_building),
            "--out",
            str(tmp_path / "R.txt"),
            "--intrinsics",
            "1e9,1e9,10,10",
        ]
    )
    assert rc == 2


# --------------------------------------------------------------------------- 4. store changed underneath
_TRUNCATE = textwrap.dedent("""
    import sys
    from inloc.store import Store
    from inloc.errors import InLocError
    root, mapped = sys.argv[1], sys.argv[2] == "1"
    s = Store(root, mapped=mapped)
    import json
    shard = json.load(open(s.root / "build.json"))["shard_size"]
    g = s.read_grids(0, shard)
    float(g.fine.sum())
    with open(s.shard_path(0), "r+b") as f:
        f.truncate(4096)   # in place, as a careless copy or a disk problem would
    try:
        float(s.read_grids(0, shard).fine.sum())
    except InLocError as e:
        print("error:", e)
        sys.exit(0)
    sys.exit(3)
""")


def test_truncated_shard_is_an_error_not_sigbus(tiny_db, tmp_path):
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1] / "src"), os.environ.get("PYTHONPATH", "")]),
    }
    for mapped, want in (("0", 0), ("1", -7)):  # -7: SIGBUS, what the mapped reads (the CLI's) still do
        db = tmp_path / f"db{mapped}"
        shutil.copytree(tiny_db, db)
        r = subprocess.run(
            [sys.executable, "-c", _TRUNCATE, str(db), mapped], env=env, capture_output=True, text=True, timeout=WAIT_S
        )
        if mapped == "0":
            assert r.returncode == 0 and "shorter" in r.stdout, (r.returncode, r.stdout, r.stderr)
        else:
            assert r.returncode in (want, 3, 0), r.returncode  # SIGBUS unless the page was cached


def test_store_changed_under_the_server_answers_503(tiny_db, tmp_path, jpeg):
    db = tmp_path / "db"
    shutil.copytree(tiny_db, db)
    loc2 = Localizer(db)
    scfg = ServeConfig()
    with running_server(create_app(loc2, serve=scfg), scfg) as url:
        assert loc2.store.mapped is False  # serve.checked_store_reads
        r = httpx.post(f"{url}/localize", files={"image": ("q.jpg", jpeg)}, timeout=300)
        assert r.status_code == 200
        shard = loc2.store.shard_path(0)
        with open(shard, "r+b") as f:
            f.truncate(4096)
        r = httpx.post(f"{url}/localize", files={"image": ("q.jpg", jpeg)}, timeout=300)
        assert r.status_code == 503 and "changed on disk" in r.json()["detail"] and "shard_00000" in r.text
        h = httpx.get(f"{url}/health", timeout=WAIT_S).json()
        assert h["status"] == "degraded" and not h["database"]["ok"]
        r = httpx.post(f"{url}/localize", files={"image": ("q.jpg", jpeg)}, timeout=300)
        assert r.status_code == 503  # stays refused (restart), and the server stays up
