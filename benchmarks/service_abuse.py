"""`inloc serve` under attack (issue 26), loopback only, bounded counts and time.

Starts `inloc serve` on a COPY of the database (a subprocess on a free 127.0.0.1 port) and runs, in order:

  paths        file paths (/etc/passwd, /proc/self/environ, a missing file, a numeric K file on the server) in
               every form field (intrinsics, floor, name, the upload's file name, unknown fields) and in URLs
  bombs        a burst of 10 PNGs of ~100 KB that declare 6000x6000 (under serve.max_pixels)
  slow         70 connections sending request headers at 1 byte a second (for --slow-s seconds)
  burst        50 concurrent /localize requests of a real query
  shard        a feature shard truncated in place while a localization runs, then requests (the SIGBUS case)

For each: the answers (status counts, a sample detail), /health latency over fresh connections every 25 ms
(p50 / p99 / max, failures) and the server's RSS before / after (VmRSS, and the peak VmHWM). At the end:
whether the server is alive. Needs a database: --db, or one built into --work (``inloc synth --preset tiny``
+ ``inloc build``) when absent.

    python benchmarks/service_abuse.py [--db DB] [--work /tmp/inloc-abuse] [--slow-s 15]
"""

from __future__ import annotations

import argparse
import collections
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
CLI = "import sys; from inloc.cli import main; sys.exit(main(sys.argv[1:]))"


def _env() -> dict:
    return {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(REPO / "src"), os.environ.get("PYTHONPATH")) if p),
    }


def _inloc(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", CLI, *args], env=_env(), check=True, **kw)


def ensure_db(db: str | None, work: Path) -> tuple[Path, Path | None]:
    """(database folder, InLoc-layout building or None)."""
    if db:
        return Path(db), None
    building, store = work / "tiny", work / "db"
    if not (store / "COMPLETE").is_file():
        work.mkdir(parents=True, exist_ok=True)
        if not building.is_dir():
            print(f"building the tiny synthetic dataset into {building} ...", flush=True)
            _inloc("synth", "--preset", "tiny", "--out", str(building), stderr=subprocess.DEVNULL)
        print(f"building its database into {store} ...", flush=True)
        _inloc("build", str(building), "--out", str(store), stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    return store, building


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of ``pid`` in MB."""
    vals = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                vals[k] = int(v.split()[0]) / 1024
    except OSError:
        return float("nan"), float("nan")
    return vals.get("VmRSS", float("nan")), vals.get("VmHWM", float("nan"))


PROBE = r"""
import socket, sys, time
host, port, period, out = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
req = b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
with open(out, "w", buffering=1) as f:
    while True:
        t = time.perf_counter()
        try:
            s = socket.create_connection((host, port), timeout=10)
            s.sendall(req)
            got = b""
            while b"\r\n\r\n" not in got:
                b = s.recv(4096)
                if not b:
                    break
                got += b
            s.close()
            code = got.split(b" ", 2)[1].decode() if got.startswith(b"HTTP/") else "no answer"
        except OSError as e:
            code = type(e).__name__
        f.write(f"{(time.perf_counter() - t) * 1000:.3f} {code}\n")
        time.sleep(period)
"""


class HealthProbe:
    """GET /health on a fresh connection every ``period_s`` from a SEPARATE small process (raw socket: the
    benchmark's own threads and GIL do not inflate the figures); latencies in ms, non-200 answers counted."""

    def __init__(self, url: str, work: Path, period_s: float = 0.025) -> None:
        host, port = url[len("http://") :].split(":")
        self.out = work / "health-probe.txt"
        self.args = [sys.executable, "-c", PROBE, host, port, str(period_s), str(self.out)]
        self.lat: list[float] = []
        self.failures: collections.Counter = collections.Counter()

    def __enter__(self) -> "HealthProbe":
        self.proc = subprocess.Popen(self.args)
        return self

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        self.proc.wait(15)
        for line in self.out.read_text().splitlines():
            ms, _, code = line.partition(" ")
            self.lat.append(float(ms))
            if code != "200":
                self.failures[code] += 1

    def summary(self) -> str:
        if not self.lat:
            return "no probes"
        a = np.array(self.lat)
        fail = (", failures " + dict(self.failures).__repr__()) if self.failures else ", no failures"
        return (
            f"{len(a)} probes: p50 {np.percentile(a, 50):.1f} ms, p99 {np.percentile(a, 99):.1f} ms, "
            f"max {a.max():.1f} ms{fail}"
        )


def _detail(r: httpx.Response) -> str:
    try:
        d = r.json().get("detail", r.json().get("status"))
    except ValueError:
        d = r.text
    d = str(d)
    return d if len(d) <= 110 else d[:107] + "..."


def post(url: str, data: bytes, name: str = "q.jpg", form: dict | None = None, timeout: float = 300) -> httpx.Response:
    return httpx.post(url + "/localize", files={"image": (name, data)}, data=form or {}, timeout=timeout)


def concurrent(n: int, fn) -> list:
    out: list = [None] * n

    def run(i):
        try:
            out[i] = fn(i)
        except Exception as e:  # noqa: BLE001 - reported as an answer
            out[i] = e

    ths = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for th in ths:
        th.start()
    for th in ths:
        th.join(600)
    return out


def counts(answers: list) -> str:
    c = collections.Counter(a.status_code if isinstance(a, httpx.Response) else type(a).__name__ for a in answers)
    return ", ".join(f"{k}: {v}" for k, v in sorted(c.items(), key=lambda kv: str(kv[0])))


# ------------------------------------------------------------------------------------------- cases
def case_paths(url: str, work: Path, image: bytes) -> list[str]:
    numeric = work / "K-on-server.txt"
    np.savetxt(numeric, [[300, 0, 160], [0, 300, 120], [0, 0, 1]])
    paths = ["/etc/passwd", "/proc/self/environ", str(work / "no-such-K.txt"), str(numeric)]
    lines, leaks = [], 0
    for p in paths:
        for field in ("intrinsics", "floor", "name", "filename", "unknown-field"):
            form = (
                {field: p}
                if field in ("intrinsics", "floor", "name")
                else ({"path": p} if field == "unknown-field" else {})
            )
            r = post(url, image, p if field == "filename" else "q.jpg", form)
            leak = any(s in r.text for s in ("root:x", "PATH=", "no such", "not a numeric matrix"))
            leaks += leak
            if field in ("intrinsics", "floor") or leak:
                lines.append(f"  {field}={p} -> {r.status_code} {_detail(r)}{'  LEAK' if leak else ''}")
            else:
                lines.append(f"  {field}={p} -> {r.status_code} ({r.json().get('status')}: a label / ignored)")
        for path in (f"/results/{p}", f"/results/{'0' * 32}/{p}", f"/{p}"):
            r = httpx.get(url + path, timeout=30)
            leak = any(s in r.text for s in ("root:x", "PATH="))
            leaks += leak
            lines.append(f"  GET {path} -> {r.status_code}{'  LEAK' if leak else ''}")
    r = httpx.get(url + "/health", headers={"host": "evil.example"}, timeout=30)
    lines.append(f"  GET /health with Host: evil.example -> {r.status_code} {r.text[:40]}")
    lines.append(f"  answers echoing file content or existence: {leaks}")
    return lines


def _bomb() -> bytes:
    import cv2

    return cv2.imencode(".png", np.zeros((6000, 6000, 3), np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, 9])[1].tobytes()


def case_bombs(url: str, bomb: bytes) -> list[str]:
    t = time.perf_counter()
    answers = concurrent(10, lambda i: post(url, bomb, f"bomb{i}.png"))
    dt = time.perf_counter() - t
    sample = next((a for a in answers if isinstance(a, httpx.Response) and a.status_code == 200), answers[0])
    return [
        f"  10 PNGs of {len(bomb) / 1024:.0f} KB declaring 6000x6000: {counts(answers)} in {dt:.1f} s",
        f"  e.g. {sample.status_code}: {_detail(sample) if isinstance(sample, httpx.Response) else sample}",
    ]


def case_slow(url: str, image: bytes, slow_s: float, n: int = 70) -> list[str]:
    host, port = url[len("http://") :].split(":")
    request = b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nUser-Agent: " + b"s" * 200 + b"\r\n\r\n"
    ends: collections.Counter = collections.Counter()
    lifetimes: list[float] = []
    lock = threading.Lock()

    def slow_client(i: int) -> None:
        t0 = time.monotonic()
        try:
            s = socket.create_connection((host, int(port)), timeout=5)
        except OSError as e:
            with lock:
                ends[f"connect failed ({type(e).__name__})"] += 1
            return
        s.setblocking(False)
        end = "still open at the end"
        for k in range(int(slow_s)):
            try:
                s.send(request[k : k + 1])
            except OSError:
                end = "closed by the server"
                break
            try:
                got = s.recv(4096)
                if got == b"":
                    end = "closed by the server"
                else:
                    end = "answered " + got.split(b"\r\n", 1)[0].decode(errors="replace").replace("HTTP/1.1 ", "")
                break
            except BlockingIOError:
                pass
            except OSError:
                end = "reset by the server"
                break
            time.sleep(1.0)
        s.close()
        with lock:
            ends[end] += 1
            lifetimes.append(time.monotonic() - t0)

    ths = [threading.Thread(target=slow_client, args=(i,), daemon=True) for i in range(n)]
    for th in ths:
        th.start()
    time.sleep(2.0)
    t = time.perf_counter()
    r = post(url, image, "during-slow.jpg")
    t_loc = time.perf_counter() - t
    for th in ths:
        th.join(slow_s + 30)
    lt = np.array(lifetimes) if lifetimes else np.zeros(1)
    return [
        f"  {n} clients sending headers at 1 byte/s for up to {slow_s:.0f} s: "
        + ", ".join(f"{k}: {v}" for k, v in sorted(ends.items())),
        f"  their connection lifetimes: median {np.median(lt):.1f} s, max {lt.max():.1f} s",
        f"  a /localize sent meanwhile: {r.status_code} ({_detail(r)}) in {t_loc:.1f} s",
    ]


def case_burst(url: str, image: bytes, intr: str | None) -> list[str]:
    t = time.perf_counter()
    answers = concurrent(50, lambda i: post(url, image, f"burst{i}.jpg", {"intrinsics": intr} if intr else None))
    dt = time.perf_counter() - t
    ok = [a for a in answers if isinstance(a, httpx.Response) and a.status_code == 200]
    busy = [a for a in answers if isinstance(a, httpx.Response) and a.status_code == 503]
    st = collections.Counter(a.json()["status"] for a in ok)
    return [
        f"  50 concurrent /localize: {counts(answers)} in {dt:.1f} s; the 200s: {dict(st)}",
        f"  e.g. 503: {_detail(busy[0]) if busy else '-'}",
    ]


def case_shard(url: str, db: Path, image: bytes, intr: str | None) -> list[str]:
    shards = sorted((db / "features").glob("shard_*.h5"))
    form = {"intrinsics": intr} if intr else None
    res: dict = {}
    th = threading.Thread(target=lambda: res.setdefault("during", post(url, image, "during.jpg", form)))
    th.start()
    time.sleep(0.3)  # the localization has started (or is queued)
    for sh in shards:
        with open(sh, "r+b") as f:  # in place: what SIGBUS'ed the mapped reads
            f.truncate(4096)
    th.join(300)
    after = [post(url, image, f"after{i}.jpg", form) for i in range(3)]
    # and a shard replaced by another file (rename over it)
    tmp = shards[0].with_name(".replacement.tmp")
    tmp.write_bytes(b"\0" * 8192)
    os.replace(tmp, shards[0])
    later = post(url, image, "later.jpg", form)
    d = res.get("during")
    return [
        f"  {len(shards)} shard(s) truncated in place to 4 KB while a request ran: that request -> "
        f"{d.status_code if d is not None else '-'} ({_detail(d) if d is not None else 'no answer'})",
        f"  3 requests after: {counts(after)}: {_detail(after[0])}",
        f"  after replacing shard_00000.h5 by another file: {later.status_code}",
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", help="database folder (default: build a tiny synthetic one in --work)")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "inloc-abuse"))
    ap.add_argument("--slow-s", type=float, default=15.0, help="how long the slow clients keep sending")
    ap.add_argument("--cases", nargs="+", default=["paths", "bombs", "slow", "burst", "shard"])
    a = ap.parse_args()
    work = Path(a.work)
    src_db, building = ensure_db(a.db, work)
    served = work / "db-served"  # the shard case damages it
    if served.exists():
        shutil.rmtree(served)
    shutil.copytree(src_db, served)
    image, intr = _query(building)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log = open(work / "server.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-c", CLI, "serve", str(served), "--host", "127.0.0.1", "--port", str(port)],
        env=_env(),
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(url + "/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                print("server did not start; see", work / "server.log")
                return 1
            time.sleep(0.2)
        m = httpx.get(url + "/map", timeout=30).json()
        print(
            f"inloc serve on {url}: database {src_db} ({m['n_images']} images, preset {m['preset']}), "
            f"limits {m['limits']}"
        )
        post(url, image, "warmup.jpg", {"intrinsics": intr} if intr else None)  # first-query caches
        bomb = _bomb()
        cases = {
            "paths": lambda: case_paths(url, work, image),
            "bombs": lambda: case_bombs(url, bomb),
            "slow": lambda: case_slow(url, image, a.slow_s),
            "burst": lambda: case_burst(url, image, intr),
            "shard": lambda: case_shard(url, served, image, intr),
        }
        worst_p99 = 0.0
        for name in a.cases:
            before = rss_mb(proc.pid)
            t = time.perf_counter()
            with HealthProbe(url, work) as probe:
                lines = cases[name]()
                time.sleep(0.5)
            after = rss_mb(proc.pid)
            if probe.lat:
                worst_p99 = max(worst_p99, float(np.percentile(probe.lat, 99)))
            print(f"\n== {name} ({time.perf_counter() - t:.1f} s)")
            print("\n".join(lines))
            print(f"  /health: {probe.summary()}")
            print(f"  server RSS: {before[0]:.0f} MB before, {after[0]:.0f} MB after (peak so far {after[1]:.0f} MB)")
        alive = proc.poll() is None
        h = httpx.get(url + "/health", timeout=10).json() if alive else None
        print(
            f"\nserver alive at the end: {alive}"
            + (
                f" (/health: status {h['status']}, database ok {h['database']['ok']})"
                if h
                else f", exit code {proc.returncode}"
            )
        )
        print(f"worst /health p99 over the cases: {worst_p99:.1f} ms")
        return 0 if alive else 1
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def _query(building: Path | None) -> tuple[bytes, str | None]:
    """A real query image (and its intrinsics) of the tiny building; else a synthetic 640x480 JPEG."""
    if building is not None:
        from inloc.datasets.inloc_layout import read_inloc_layout

        q = read_inloc_layout(building).queries[0]
        c = q.camera
        return q.image_path.read_bytes(), f"{c.fx!r},{c.fy!r},{c.cx!r},{c.cy!r}"
    import cv2

    rng = np.random.default_rng(0)
    return cv2.imencode(".jpg", rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))[1].tobytes(), None


if __name__ == "__main__":
    sys.path.insert(0, str(REPO / "src"))
    sys.exit(main())
