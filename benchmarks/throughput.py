"""Batch throughput of ``Localizer.localize_batch`` (= ``inloc localize``) in one process vs on worker
processes, and that both give the same answers (issue 13, part 2).

    python benchmarks/throughput.py --db /tmp/demo_db --building /tmp/demo [--workers 1,2] [--queries 40]

Prints queries per second (wall, whole batch including the workers' start-up) and CPU seconds per query (all
processes) per setting, and whether every query's status, database image and pose agree with the first
setting's. Wall times on a shared machine are noisy: run it on an idle one.
"""
from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from inloc.datasets.inloc_layout import read_inloc_layout
from inloc.datasets.model import Query
from inloc.geometry import pose_error
from inloc import Localizer


def _cpu() -> float:
    """CPU seconds of this process and of its finished children (the worker processes, once their pool is shut
    down): steadier than wall time on a box whose speed drifts, though it also grows when the box is slow."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--db", required=True)
    p.add_argument("--building", required=True, help="InLoc-layout folder whose query/ images are localized")
    p.add_argument("--workers", default="1,2")
    p.add_argument("--queries", type=int, default=None)
    a = p.parse_args()
    ds = read_inloc_layout(a.building)
    queries = [Query(q.name, q.image_path, q.camera) for q in ds.queries][: a.queries]
    loc = Localizer(a.db, dataset=ds)
    first = None
    for w in (int(x) for x in a.workers.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            t, cpu = time.perf_counter(), _cpu()
            res = loc.localize_batch(queries, Path(tmp) / "r.txt", progress=False, workers=w)
            wall, cpu = time.perf_counter() - t, _cpu() - cpu
        same = ""
        if first is None:
            first = res
        else:
            agree = sum((x.status, x.db_name) == (y.status, y.db_name) and
                        (x.pose is None or pose_error(x.pose, y.pose)[0] < 1e-6) for x, y in zip(res, first))
            same = f"; {agree}/{len(res)} answers identical to workers={a.workers.split(',')[0]}"
        med = np.median([r.timings.get("total", np.nan) for r in res])
        print(f"workers {w}: {len(res)} queries in {wall:.1f} s = {len(res) / wall:.2f} queries/s "
              f"(median per-query latency {med:.2f} s; {cpu / len(res):.2f} CPU s per query, all processes){same}",
              flush=True)


if __name__ == "__main__":
    main()
