"""`inloc serve` cost: /localize over loopback HTTP vs the in-process ``Localizer.localize`` (the HTTP overhead),
and requests per second with 1, 2 and 4 concurrent clients (bounded run). One Localizer serves both paths
(same process, same caches); per query the two paths alternate which goes first so neither always gets the
warm caches. Prints a markdown table.

    nice -n 10 python benchmarks/service.py --db DB --queries BUILDING [--n 4] [--rounds 2]
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

import httpx

from common import Localizer, Query, md_header, median_time
from inloc.client import localize as http_localize
from inloc.datasets.inloc_layout import read_inloc_layout
from inloc.service import create_app, running_server


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--db", required=True)
    ap.add_argument("--queries", required=True, help="InLoc-layout folder whose queries are sent")
    ap.add_argument("--n", type=int, default=4, help="queries for the latency comparison")
    ap.add_argument("--rounds", type=int, default=1, help="requests per client in the throughput runs")
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 2, 4])
    a = ap.parse_args()

    loc = Localizer(a.db)
    qs = [Query(q.name, q.image_path, q.camera) for q in read_inloc_layout(a.queries).queries][: a.n]
    intr = {q.name: f"{q.camera.fx!r},{q.camera.fy!r},{q.camera.cx!r},{q.camera.cy!r}" for q in qs}
    scfg = loc.config.serve
    scfg.max_waiting = max(scfg.max_waiting, max(a.clients))  # no 503 in the throughput runs
    with running_server(create_app(loc), scfg) as url, httpx.Client(timeout=600) as c:
        # pure HTTP cost: /health, and an upload refused at decoding (multipart + header parse, no queue)
        t_health = median_time(lambda: c.get(url + "/health"), 20)
        bad = b"\xff\xd8\xff" + b"\0" * len(qs[0].image_path.read_bytes())
        t_reject = median_time(lambda: c.post(url + "/localize", files={"image": ("bad.jpg", bad)}), 10)
        loc.localize(qs[0])  # warm-up (untimed): first-query caches (scan points, shards) for both paths
        rows = []
        for i, q in enumerate(qs):

            def inproc():
                t = time.perf_counter()
                r = loc.localize(q)
                return time.perf_counter() - t, r

            def http():
                t = time.perf_counter()
                r = http_localize(url, q.image_path, intr[q.name], client=c)
                return time.perf_counter() - t, r

            (t1, r1), (t2, r2) = (inproc(), http()) if i % 2 == 0 else tuple(reversed((http(), inproc())))
            same = r1.status == r2["status"] and r1.db_name == r2["database_image"]
            rows.append((q.name, t1, t2, r2["timings"]["server_total"], same))
        print(f"database {a.db}: {len(loc.db)} images; preset {loc.config.name}; {len(qs)} queries\n")
        print(md_header("query", "in-process s", "HTTP s", "server-side s", "HTTP - in-process s", "same answer"))
        for n, t1, t2, ts, same in rows:
            print(f"| {n} | {t1:.2f} | {t2:.2f} | {ts:.2f} | {t2 - t1:+.2f} | {same} |")
        d = [t2 - t1 for _, t1, t2, _, _ in rows]
        o = [t2 - ts for _, _, t2, ts, _ in rows]
        print(
            f"\nmedian HTTP - in-process {statistics.median(d):+.3f} s (run-to-run noise of one localization "
            f"included); median client - server-side time {statistics.median(o) * 1e3:.1f} ms; "
            f"GET /health {t_health * 1e3:.1f} ms; refused upload of {len(bad) // 1024} KiB {t_reject * 1e3:.1f} ms\n"
        )

        print(md_header("clients", "requests", "wall s", "requests/s", "mean latency s", "503s"))
        for k in a.clients:
            lat, codes, lock = [], [], threading.Lock()

            def client(j):
                with httpx.Client(timeout=600) as cc:
                    for r in range(a.rounds):
                        q = qs[(j + r * k) % len(qs)]
                        t = time.perf_counter()
                        resp = cc.post(
                            url + "/localize",
                            files={"image": (q.name, q.image_path.read_bytes())},
                            data={"intrinsics": intr[q.name]},
                        )
                        with lock:
                            lat.append(time.perf_counter() - t)
                            codes.append(resp.status_code)

            t0 = time.perf_counter()
            ths = [threading.Thread(target=client, args=(j,)) for j in range(k)]
            for th in ths:
                th.start()
            for th in ths:
                th.join(900)
            wall = time.perf_counter() - t0
            print(
                f"| {k} | {len(codes)} | {wall:.1f} | {len(codes) / wall:.3f} | {statistics.mean(lat):.2f} | "
                f"{sum(x == 503 for x in codes)} |"
            )


if __name__ == "__main__":
    main()
