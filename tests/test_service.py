"""`inloc serve`: a real uvicorn server on a free loopback port, spoken to with httpx (issue 15)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")
pytest.importorskip("fastapi")

from inloc import LocalizationResult, Localizer  # noqa: E402
from inloc.client import ServiceBusy, localize  # noqa: E402
from inloc.datasets.inloc_layout import read_inloc_layout  # noqa: E402
from inloc.errors import InLocError  # noqa: E402
from inloc.geometry import pose_error  # noqa: E402
from inloc.service import create_app, running_server  # noqa: E402

WAIT_S = 60  # every wait below is bounded by this


@pytest.fixture(scope="module")
def loc(tiny_db):
    return Localizer(tiny_db)


@pytest.fixture(scope="module")
def server(loc):
    with running_server(create_app(loc), loc.config.serve) as url:
        yield url


def _intr(cam) -> str:
    return f"{cam.fx!r},{cam.fy!r},{cam.cx!r},{cam.cy!r}"


def test_localize_over_http_matches_in_process(server, tiny_building, tiny_results):
    ds = read_inloc_layout(tiny_building)
    ref = ds.reference_poses()
    k = next(i for i, r in enumerate(tiny_results) if r.localized)
    q, want = ds.queries[k], tiny_results[k]
    r = localize(server, q.image_path, _intr(q.camera), timeout_s=300)
    assert r["status"] == "localized" and r["query"] == q.name
    assert r["database_image"] == want.db_name and r["floor"] == q.floor
    got_q, got_t = np.array(r["pose"]["q_wxyz"]), np.array(r["pose"]["t"])
    assert np.allclose(got_q, want.pose.quaternion, atol=1e-9) and np.allclose(got_t, want.pose.t, atol=1e-9)
    assert np.allclose(r["camera_center"], want.pose.center, atol=1e-9)
    best = next(c for c in want.candidates if c.db_name == want.db_name)
    assert r["inliers"] == best.n_inliers and r["pv_score"] == pytest.approx(best.pv_score)
    dt, dr = pose_error(ref[q.name], want.pose)
    from inloc.geometry import Pose

    dt_http, dr_http = pose_error(ref[q.name], Pose.from_qt(got_q, got_t))
    assert dt_http < 0.25 and dr_http < 10.0 and dt_http == pytest.approx(dt, abs=1e-6)
    assert {"features", "matching", "pnp", "pv", "queue_wait", "server_total"} <= set(r["timings"])
    assert r["camera"]["source"] == "given" and r["camera"]["fx"] == pytest.approx(q.camera.fx)
    # the page's images of this result, by its id (never by a path)
    for kind, magic in (
        ("query.jpg", b"\xff\xd8"),
        ("database.jpg", b"\xff\xd8"),
        ("rendering.jpg", b"\xff\xd8"),
        ("map.png", b"\x89PNG"),
    ):
        resp = httpx.get(f"{server}/results/{r['id']}/{kind}", timeout=WAIT_S)
        assert resp.status_code == 200 and resp.content[: len(magic)] == magic, kind
    assert httpx.get(f"{server}/results/{r['id']}", timeout=WAIT_S).json()["pose"] == r["pose"]
    assert httpx.get(f"{server}/results/{'0' * 32}/map.png", timeout=WAIT_S).status_code == 404
    assert httpx.get(f"{server}/results/{r['id']}/..%2F..%2Fetc%2Fpasswd", timeout=WAIT_S).status_code == 404


def test_bad_requests_are_4xx_and_the_server_survives(server, tiny_building):
    q = read_inloc_layout(tiny_building).queries[0]
    data = q.image_path.read_bytes()
    cases = [
        ({"image": ("x.jpg", b"not an image at all")}, {}, 400, "cannot read image header"),
        ({"image": ("x.jpg", data[: len(data) // 2])}, {}, 400, "truncated"),
        ({"image": ("x.jpg", data)}, {"intrinsics": "1,2,3"}, 400, "fx,fy,cx,cy"),
        ({"image": ("x.jpg", data)}, {"intrinsics": "-5,100,160,120"}, 400, "invalid camera intrinsics"),
        ({"image": ("x.jpg", data)}, {"intrinsics": "250,250,3000,2000"}, 400, "outside"),
        ({"image": ("x.jpg", data)}, {"floor": "F99"}, 400, "unknown floor"),
        ({"image": ("../../etc/passwd", data)}, {"floor": "../.."}, 400, "unknown floor"),
    ]
    for files, form, code, text in cases:
        resp = httpx.post(f"{server}/localize", files=files, data=form, timeout=WAIT_S)
        assert resp.status_code == code and text in resp.json()["detail"], (form, resp.text)
    assert httpx.post(f"{server}/localize", data={"floor": "F1"}, timeout=WAIT_S).status_code == 422  # no image
    with pytest.raises(InLocError, match="400"):
        localize(server, b"\x89PNG\r\n\x1a\n garbage", name="bad.png")
    h = httpx.get(f"{server}/health", timeout=WAIT_S).json()
    assert h["status"] == "ok" and h["queue"]["pending"] == 0


def test_request_size_limit(loc, tiny_building):
    q = read_inloc_layout(tiny_building).queries[0]
    scfg = loc.config.serve.__class__(max_upload_mb=0.001, max_pixels=10)  # 1 KiB body, 10 pixels
    with running_server(create_app(loc, serve=scfg), scfg) as url:
        resp = httpx.post(f"{url}/localize", files={"image": ("q.jpg", q.image_path.read_bytes())}, timeout=WAIT_S)
        assert resp.status_code == 413 and "limit" in resp.json()["detail"]
        body = b"x" * (200 * 1024)  # chunked (no Content-Length): refused while it streams in, still 413
        resp = httpx.post(
            f"{url}/localize",
            content=(body[i : i + 8192] for i in range(0, len(body), 8192)),
            headers={"content-type": "multipart/form-data; boundary=b"},
            timeout=WAIT_S,
        )
        assert resp.status_code == 413
        import cv2

        tiny_png = cv2.imencode(".png", np.zeros((16, 16, 3), np.uint8))[1].tobytes()  # 256 pixels > 10
        resp = httpx.post(f"{url}/localize", files={"image": ("q.png", tiny_png)}, timeout=WAIT_S)
        assert resp.status_code == 400 and "pixels" in resp.json()["detail"]
        assert httpx.get(f"{url}/health", timeout=WAIT_S).status_code == 200


class _Blocked:
    """The Localizer's interface; ``localize`` waits until released (deterministic 'slow' work)."""

    def __init__(self, loc):
        self._loc, self.entered, self.release = loc, threading.Event(), threading.Event()

    def __getattr__(self, name):
        return getattr(self._loc, name)

    def localize(self, query, floor=None):
        self.entered.set()
        self.release.wait(WAIT_S)
        return LocalizationResult(query.name, "failed", reason="blocked test localizer", camera=query.camera)


def test_full_queue_answers_503_at_once(loc, tiny_building):
    data = read_inloc_layout(tiny_building).queries[0].image_path.read_bytes()
    blocked = _Blocked(loc)
    scfg = loc.config.serve.__class__(max_waiting=1)
    answers: dict[str, int] = {}
    with running_server(create_app(blocked, serve=scfg), scfg) as url:

        def post(tag):
            answers[tag] = httpx.post(
                f"{url}/localize", files={"image": (f"{tag}.jpg", data)}, timeout=WAIT_S
            ).status_code

        first = threading.Thread(target=post, args=("running",))
        first.start()
        assert blocked.entered.wait(WAIT_S)
        second = threading.Thread(target=post, args=("waiting",))
        second.start()
        for _ in range(WAIT_S * 100):  # bounded: until the second request is admitted (1 running + 1 waiting)
            if httpx.get(f"{url}/health", timeout=WAIT_S).json()["queue"]["pending"] == 2:
                break
            threading.Event().wait(0.01)
        else:
            pytest.fail("second request was never queued")
        resp = httpx.post(f"{url}/localize", files={"image": ("third.jpg", data)}, timeout=5)
        assert resp.status_code == 503 and resp.headers.get("retry-after") == "1"
        with pytest.raises(ServiceBusy):
            localize(url, data, name="fourth.jpg", timeout_s=5)
        blocked.release.set()
        first.join(WAIT_S)
        second.join(WAIT_S)
        assert answers == {"running": 200, "waiting": 200}
        assert httpx.get(f"{url}/health", timeout=WAIT_S).json()["queue"]["pending"] == 0


def test_health_map_and_page(server, loc):
    h = httpx.get(f"{server}/health", timeout=WAIT_S).json()
    assert h["status"] == "ok" and h["queue"]["capacity"] == 1 + loc.config.serve.max_waiting
    m = httpx.get(f"{server}/map", timeout=WAIT_S).json()
    assert m["n_images"] == len(loc.db) and m["preset"] == loc.config.name
    assert {f["name"]: f["n_images"] for f in m["floors"]} == {f: int((loc.floors == f).sum()) for f in set(loc.floors)}
    assert m["build"]["n_images"] == len(loc.db) and m["build"]["completed"]
    page = httpx.get(f"{server}/", timeout=WAIT_S)
    assert page.status_code == 200 and "/localize" in page.text and "FormData" in page.text
    assert httpx.get(f"{server}/example.jpg", timeout=WAIT_S).status_code == 404  # none configured


def test_cli_query(server, tiny_building, capsys):
    from inloc.cli import main

    q = read_inloc_layout(tiny_building).queries[0]
    rc = main(["query", server, str(q.image_path), "--intrinsics", "1,2"])
    assert rc == 2 and "400" in capsys.readouterr().err
