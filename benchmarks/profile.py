"""Per-stage time per query and peak memory of the Localizer, per preset and dataset (issue 9, part 2).

    python benchmarks/profile.py --building /tmp/demo [--db-default /tmp/demo_db] \
        --rgbd /work/shared/data/7scenes-redkitchen [--presets default,fast,paper] [--queries 5] \
        [--db-limit 72] [--paper-db-limit 4] [--paper-queries 1] [--work /tmp/inloc_profile] \
        [--real-split wide0.75 --real-db /tmp/inloc_real_frames/wide0.75_{preset}] [--old-tree /tmp/old]

``--old-tree DIR``: a git worktree of an earlier commit (``git worktree add /tmp/old <commit>``); every
(dataset, preset) then also runs with that tree's ``src`` (same databases, same queries, one run on the same
machine, old and new alternating) and the table shows both, per stage. ``--real-split``: the queries and
database of one ``benchmarks/real_frames.py`` split (e.g. ``wide0.75``: database frames >= 0.75 m from
every query) instead of every n-th frame.

``--building``: an InLoc-layout synthetic building (``inloc synth --preset demo --out DIR``, ~3-8 min here).
Each (dataset, preset) runs in its own child process, so the peak resident memory (``ru_maxrss``) is that
run's own: "build" = after building the database, "peak" = after the queries too.
Database subsets: ``--db-limit N`` keeps the first whole scans of the building (or
the first N views of the first scan when N is smaller than a scan) (real frames: every
(400 // N)-th of 600-999, default every 10th = 40 frames) so a build fits here; ``--db-default DIR`` reuses an already built default database of
the full building for ``default``. Note that ``matching`` cost per query grows with min(top_k, database
size) and stops growing once the database exceeds top_k (default 100, fast 30).
``paper`` needs NetVLAD weights: RANDOM weights in the published pytorch-NetVlad checkpoint layout (VGG16 +
NetVLAD 64 x 512, no WPCA) are written to ``--work`` and ``retrieval.netvlad_weights`` points at them: the
TIMING is the paper network's, its accuracy is meaningless. VGG16 runs on the CPU at dense.max_side 1600.

Stages: the Localizer's own timings (load, features, retrieval, matching, homography, pnp, pv, total) plus
a split measured by wrapping functions (benchmark-only instrumentation, no library change):
``dense_grids`` (extract_grids: DenseRootSIFT coarse/fine, inside features), ``grid_io`` (reading database
grids from the store, inside matching), ``points`` (loading/fusing DensePV point clouds), ``render``
(z-buffer) and ``pv_sift`` (DenseRootSIFT of the query and renderings, inside pv); ``cpu`` = process CPU
seconds of the whole query (all threads; the stable figure on a loaded machine).
Wall times on a shared box are noisy: medians over the queries are printed. ``box`` = ms of a fixed
single-thread workload (numpy GEMM, OpenCV filters, a sort; not inloc code) before / after a run's queries:
the machine's speed at that moment; ``steal`` = the share of the whole machine's CPU time that the VM's host took
away during the run's queries (``/proc/stat``; one busy thread can read fine while two get ~1.3 cores).
``--repeat N`` runs old and new alternately N times and adds a summary: medians over the runs, and every run's
old / new ratio (the figure that survives a drifting machine).
"""
from __future__ import annotations

import argparse
import functools
import json
import resource
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # this file is named like the stdlib ``profile`` module: do not shadow it

STAGES = ("load", "features", "dense_grids", "retrieval", "matching", "grid_io", "homography", "pnp", "pv",
          "points", "render", "pv_sift", "total", "cpu")
ACC: dict[str, float] = defaultdict(float)


def _wrap(owner, name: str, key: str, clock=time.perf_counter, acc: dict | None = None) -> None:
    """Replace ``owner.name`` by a version adding its ``clock`` seconds to ``acc[key]`` (default ``ACC``)."""
    fn = getattr(owner, name)
    acc = ACC if acc is None else acc

    @functools.wraps(fn)
    def timed(*a, **kw):
        t = clock()
        try:
            return fn(*a, **kw)
        finally:
            acc[key] += clock() - t

    setattr(owner, name, timed)


def instrument() -> None:
    import inloc.localizer as L
    import inloc.verify.pv as PV
    from inloc.store import Store

    _wrap(L, "extract_grids", "dense_grids")
    _wrap(Store, "read_grids", "grid_io")
    _wrap(L.Localizer, "points_for", "points")
    _wrap(PV, "render_points", "render")
    _wrap(PV, "pv_descriptors", "pv_sift")


def box_ms(repeats: int = 7) -> float:
    """Speed of the machine right now: median ms of a fixed single-thread workload of the pipeline's kinds
    (a float32 GEMM, 8 separable filters at 504x378, a 1M-element sort), independent of the inloc code. This
    VM's speed drifts up to 2x within minutes (benchmarks/RESULTS.md "Fourth round"): a row is comparable with
    another only at a similar ``box`` figure."""
    import cv2
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(0)
    a, b = rng.random((900, 128), np.float32), rng.random((128, 4 * 900), np.float32)
    planes, k = rng.random((8, 378, 504), np.float32), np.float32(1) - np.abs(np.arange(-7, 8, dtype=np.float32)) / 8
    v = rng.random(1 << 20).astype(np.float32)
    ts = []
    with threadpool_limits(1):
        n = cv2.getNumThreads()
        cv2.setNumThreads(1)
        for _ in range(repeats):
            t = time.perf_counter()
            a @ b
            for pl in planes:
                cv2.sepFilter2D(pl, -1, k, k)
            np.sort(v)
            ts.append(time.perf_counter() - t)
        cv2.setNumThreads(n)
    return float(np.median(ts) * 1e3)


def cpu_jiffies() -> tuple[int, int] | None:
    """(stolen, total) CPU time of the whole machine so far, in jiffies (Linux ``/proc/stat``; None elsewhere).
    On a VM, "steal" is time the host gave this machine's virtual cores to someone else: at 30 % steal two busy
    threads get ~1.3 cores, so wall times say little (benchmarks/RESULTS.md "Sixth round")."""
    try:
        v = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return (v[7] if len(v) > 7 else 0), sum(v[:8])


def steal_pct(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    if before is None or after is None or after[1] <= before[1]:
        return None
    return 100.0 * (after[0] - before[0]) / (after[1] - before[1])


def maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def _spread(items: list, n: int | None) -> list:
    if not n or n >= len(items):
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]


def synth_data(building: str, db_limit: int | None, n_queries: int):
    """(Dataset subset, queries): the first whole scans of the building up to ``db_limit`` cutouts."""
    from inloc.datasets.inloc_layout import read_inloc_layout
    from inloc.datasets.model import Dataset

    ds = read_inloc_layout(building)
    if db_limit and db_limit < len(ds.database):
        keep_scans: list[str] = []
        count: dict[str, int] = defaultdict(int)
        for d in ds.database:
            count[d.scan] += 1
        for s in dict.fromkeys(d.scan for d in ds.database):  # scans in order
            if sum(count[k] for k in keep_scans) + count[s] > db_limit and keep_scans:
                break
            keep_scans.append(s)
        db = [d for d in ds.database if d.scan in keep_scans][:db_limit]  # < one scan: its first views
        floors = {d.floor for d in db}
        qs = [q for q in ds.queries if q.floor in floors]
        ds = Dataset(ds.name, db, qs, {s: ds.scans[s] for s in keep_scans if s in ds.scans},
                     tuple(f for f in ds.query_floors if f in floors))
    return ds, _spread(ds.queries, n_queries)


def real_data(root: str, db_limit: int | None, n_queries: int, split: str | None = None):
    import importlib.util

    spec = importlib.util.spec_from_file_location("real_frames", Path(__file__).parent / "real_frames.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    read_frames = mod.read_frames

    qs = read_frames(root, "300:450:5", as_queries=True).queries
    if split:
        src, _ = mod.split_source(split, root, "600:1000", np.array([q.pose.center for q in qs]), 2)
        ds = src if not isinstance(src, mod.SourceSpec) else mod.read_frames(root, src.frames)
        return ds, _spread(qs, n_queries)
    step = 10 if not db_limit else max(1, 400 // db_limit)
    ds = read_frames(root, f"600:1000:{step}")
    return ds, _spread(qs, n_queries)


def run_one(a) -> dict:
    """Child process: build (or reuse) one database, localize the queries, return the profile."""
    from inloc.config import get_config
    from inloc import Localizer, build_database
    from inloc.store import Store

    cfg = get_config(a.preset)
    note = ""
    if a.preset == "paper":
        from inloc.features.vgg16 import random_weights

        w = Path(a.work) / "netvlad_random_pytorch.pth.tar"
        if not w.is_file():
            random_weights("pytorch", w, seed=0, whiten_dim=None)
        cfg.retrieval.netvlad_weights, cfg.retrieval.netvlad_format = str(w), "pytorch"
        note = "RANDOM NetVLAD weights (pytorch-NetVlad layout, no WPCA): timing only"
    paper = a.preset == "paper"
    limit = a.paper_db_limit if paper else a.db_limit
    nq = a.paper_queries if paper else a.queries
    if a.dataset == "synth":
        ds, queries = synth_data(a.building, limit, nq)
    else:
        ds, queries = real_data(a.rgbd, limit, nq, a.real_split)
    db_dir = Path(a.work) / f"{a.dataset}{'_' + a.real_split if a.dataset == 'real' and a.real_split else ''}_{a.preset}_{len(ds.database)}"
    if a.dataset == "synth" and a.preset == "default" and a.db_default:
        db_dir, ds, queries = Path(a.db_default), *synth_data(a.building, None, nq)
    if a.dataset == "real" and a.real_db and Store(a.real_db.format(preset=a.preset)).is_complete:
        db_dir = Path(a.real_db.format(preset=a.preset))  # e.g. a real_frames.py database of the same frames
    build_s = None
    if not Store(db_dir).is_complete:
        t = time.perf_counter()
        build_database(ds, cfg, db_dir, progress=False)
        build_s = time.perf_counter() - t
    rss_build = maxrss_mib()
    loc = Localizer(db_dir, cfg, dataset=ds)
    instrument()
    box = box_ms()
    jiffies = cpu_jiffies()
    per_q: list[dict] = []
    statuses = []
    for q in queries:
        ACC.clear()
        c = time.process_time()
        r = loc.localize(q)
        ACC["cpu"] = time.process_time() - c
        statuses.append(r.status if r.status != "failed" else f"failed: {r.reason}")
        per_q.append({**r.timings, **ACC})
    steal = steal_pct(jiffies, cpu_jiffies())
    med = {s: float(np.median([t.get(s, 0.0) for t in per_q])) for s in STAGES}
    top = max((s for s in ("features", "retrieval", "matching", "homography", "pnp", "pv")), key=med.get)
    return {"dataset": a.dataset, "preset": a.preset, "n_db": len(loc.db), "n_queries": len(queries),
            "top_k": loc.config.retrieval.top_k, "rerank_top": loc.config.homography.rerank_top,
            "build_s_per_image": None if build_s is None else build_s / len(loc.db),
            "rss_build_mib": rss_build, "rss_peak_mib": maxrss_mib(), "median_s": med, "top_cost": top,
            "statuses": statuses, "note": note, "db_dir": str(db_dir), "box_ms": box, "box_ms_after": box_ms(),
            "steal_pct": steal}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--building", help="synthetic building (InLoc layout)")
    p.add_argument("--db-default", help="an already built default-preset database of --building (reused)")
    p.add_argument("--rgbd", help="7-Scenes-style RGB-D frames folder")
    p.add_argument("--real-db", help="reuse built databases of the real frames: a path with {preset}, e.g. "
                   "/tmp/inloc_real_frames/sparse20_{preset} (their frames must match --db-limit's)")
    p.add_argument("--presets", default="default,fast,paper")
    p.add_argument("--queries", type=int, default=5)
    p.add_argument("--db-limit", type=int, default=None, help="database subset size (whole scans)")
    p.add_argument("--paper-db-limit", type=int, default=4)
    p.add_argument("--paper-queries", type=int, default=1)
    p.add_argument("--work", default="/tmp/inloc_profile")
    p.add_argument("--json", default=None)
    p.add_argument("--real-split", default=None, help="a benchmarks/real_frames.py split, e.g. wide0.75")
    p.add_argument("--old-tree", default=None, help="worktree of an earlier commit: run its src too (old vs new)")
    p.add_argument("--repeat", type=int, default=1, help="run every (dataset, preset, code) this many times, "
                   "old and new alternating: medians over the runs and the per-run old / new ratios are printed")
    p.add_argument("--one", nargs=2, metavar=("DATASET", "PRESET"), help=argparse.SUPPRESS)
    a = p.parse_args()
    Path(a.work).mkdir(parents=True, exist_ok=True)
    if a.one:
        a.dataset, a.preset = a.one
        print("RESULT " + json.dumps(run_one(a)), flush=True)
        return
    datasets = [d for d, v in (("synth", a.building), ("real", a.rgbd)) if v]
    if not datasets:
        raise SystemExit("give --building and/or --rgbd")
    import os

    trees = [("new", str(Path(__file__).resolve().parents[1] / "src"))]
    if a.old_tree:  # old first: a database it builds is read by the new code too (not always the reverse)
        trees.insert(0, ("old", str(Path(a.old_tree).resolve() / "src")))
    rows = []
    for ds in datasets:
        for preset in a.presets.split(","):
            for run in range(max(1, a.repeat)):
                for code, src in trees:  # old and new back to back: the same machine state for both
                    cmd = [sys.executable, __file__, "--one", ds, preset] + [
                        x for k, v in vars(a).items()
                        if k not in ("one", "presets", "json", "old_tree", "repeat") and v is not None
                        for x in (f"--{k.replace('_', '-')}", str(v))]
                    env = {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}
                    t = time.perf_counter()
                    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
                    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
                    if proc.returncode != 0 or not line:
                        print(f"{ds}/{preset}/{code}: FAILED (rc {proc.returncode})\n{proc.stderr[-2000:]}", flush=True)
                        continue
                    r = json.loads(line[0][len("RESULT "):])
                    r["wall_s"], r["code"], r["run"] = time.perf_counter() - t, code, run
                    rows.append(r)
                    m = r["median_s"]
                    print(f"{ds}/{preset}/{code} (run {run + 1}, box {r['box_ms']:.0f} / {r['box_ms_after']:.0f} ms, "
                          f"steal {_pct(r.get('steal_pct'))}): "
                          f"db {r['n_db']}, {r['n_queries']} queries, top-k {r['top_k']}, top cost {r['top_cost']}, "
                          f"peak {r['rss_peak_mib']:.0f} MiB; " +
                          ", ".join(f"{s} {m[s]:.2f}" for s in STAGES) + (f" [{r['note']}]" if r["note"] else ""),
                          flush=True)
    print("\n| dataset | preset | code | db / queries | " + " | ".join(STAGES) +
          " | top cost | build s/img | RSS after build / peak (MiB) | box ms | steal |")
    print("|" + "---|" * (len(STAGES) + 9))
    for r in rows:
        b = "reused" if r["build_s_per_image"] is None else f"{r['build_s_per_image']:.2f}"
        print(f"| {r['dataset']} | {r['preset']} | {r['code']} | {r['n_db']} / {r['n_queries']} | " +
              " | ".join(f"{r['median_s'][s]:.2f}" for s in STAGES) +
              f" | {r['top_cost']} | {b} | {r['rss_build_mib']:.0f} / {r['rss_peak_mib']:.0f} | "
              f"{r['box_ms']:.0f} / {r['box_ms_after']:.0f} | {_pct(r.get('steal_pct'))} |")
    if a.repeat > 1:
        _summary(rows)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f} %"


def _summary(rows: list[dict]) -> None:
    """Per (dataset, preset): median total / cpu over the runs per code, and each run's old / new ratio."""
    print("\n| dataset | preset | code | runs | total: median (min-max) | cpu: median | old / new total per run |")
    print("|---|---|---|---|---|---|---|")
    for key in dict.fromkeys((r["dataset"], r["preset"]) for r in rows):
        mine = [r for r in rows if (r["dataset"], r["preset"]) == key]
        by = {c: {r["run"]: r for r in mine if r["code"] == c} for c in ("old", "new")}
        ratios = [by["old"][k]["median_s"]["total"] / by["new"][k]["median_s"]["total"]
                  for k in by["new"] if k in by["old"]]
        for code, runs in by.items():
            if not runs:
                continue
            tot = [r["median_s"]["total"] for r in runs.values()]
            cpu = [r["median_s"]["cpu"] for r in runs.values()]
            rat = ", ".join(f"{x:.2f}" for x in ratios) + f" (median {np.median(ratios):.2f})" if ratios and code == "new" else ""
            print(f"| {key[0]} | {key[1]} | {code} | {len(runs)} | {np.median(tot):.2f} ({min(tot):.2f}-{max(tot):.2f}) | "
                  f"{np.median(cpu):.2f} | {rat} |")


if __name__ == "__main__":
    main()
