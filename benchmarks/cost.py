"""What does a query cost? Per-stage time, CPU and memory of the Localizer, batch throughput, huge query
photos, synthetic-building generation. One script, one subcommand per measurement:

    python benchmarks/cost.py profile --building /tmp/demo [--db-default /tmp/demo_db] \
        --data /work/shared/data/7scenes-redkitchen [--presets default,fast,paper] [--queries 5] \
        [--db-limit 72] [--paper-db-limit 4] [--paper-queries 1] [--work /tmp/inloc_profile] \
        [--real-split wide0.75 --real-db /tmp/inloc_real_frames/wide0.75_{preset}] [--old-tree /tmp/old] [--repeat N]
    python benchmarks/cost.py cpu --building /tmp/demo --db /tmp/demo_db --queries 10 --out new.json
    python benchmarks/cost.py cpu --data /work/shared/data/7scenes-redkitchen --real-split wide0.75 \
        --db /tmp/rf/wide0.75_default --queries 10 --out new.json [--compare old.json]
    python benchmarks/cost.py throughput --db /tmp/demo_db --building /tmp/demo [--workers 1,2] [--queries 40]
    python benchmarks/cost.py huge-image [--size 12000x9000] [--max-side 1600]
    python benchmarks/cost.py generate --preset demo --out /tmp/demo          # synthetic building, full
    python benchmarks/cost.py generate --preset large --scans 4 --queries 8   # a fraction, extrapolated

``profile`` (issue 9, part 2): per-stage wall time per query and peak memory, per preset and dataset.
``--old-tree DIR``: a git worktree of an earlier commit (``git worktree add /tmp/old <commit>``); every
(dataset, preset) then also runs with that tree's ``src`` (same databases, same queries, one run on the same
machine, old and new alternating) and the table shows both, per stage. ``--real-split``: the queries and
database of one real-frame split (common.py; e.g. ``wide0.75``: database frames >= 0.75 m from every query)
instead of every n-th frame.
``--building``: an InLoc-layout synthetic building (``inloc synth --preset demo --out DIR``, ~3-8 min here).
Each (dataset, preset) runs in its own child process, so the peak resident memory (``ru_maxrss``) is that
run's own: "build" = after building the database, "peak" = after the queries too.
Database subsets: ``--db-limit N`` keeps the first whole scans of the building (or
the first N views of the first scan when N is smaller than a scan) (real frames: every
(400 // N)-th of 600-999, default every 10th = 40 frames) so a build fits here; ``--db-default DIR`` reuses an
already built default database of the full building for ``default``. Note that ``matching`` cost per query
grows with min(top_k, database size) and stops growing once the database exceeds top_k (default 100, fast 30).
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
the machine's speed at that moment; ``steal`` = the share of the whole machine's CPU time that the VM's host
took away during the run's queries (``/proc/stat``; one busy thread can read fine while two get ~1.3 cores).
``--repeat N`` runs old and new alternately N times and adds a summary: medians over the runs, and every run's
old / new ratio (the figure that survives a drifting machine).

``cpu`` (issue 13): CPU seconds per query per stage, one thread, and the answers, to compare two source trees.
Run it once per tree (``PYTHONPATH=<tree>/src``) on the same database and queries. CPU time
(``time.process_time``, the whole process at ``num_threads`` = 1) is the figure that stays comparable on a
shared machine; wall time is not printed. Stages are measured by wrapping the Localizer's stage methods
(benchmark-only instrumentation): ``features``, ``verify_shortlist`` (coarse matching + homographies of the
shortlist), ``fine_matches`` (coarse-to-fine matching of the candidates, database grid reads included),
``pnp``, ``pv``; inside them ``c2f`` (``match_coarse_to_fine``) and ``grid_io`` (``Store.read_grids``: every
database grid read, coarse-only ones of the shortlist too). The first query runs once untimed (page cache,
caches). ``--compare``: whether every answer (status, database image, pose bit for bit, every candidate's
counts, PV score and position, the shortlist) equals that of an earlier ``--out`` file.

``throughput`` (issue 13, part 2): batch throughput of ``Localizer.localize_batch`` (= ``inloc localize``) in
one process vs on worker processes, and that both give the same answers. Prints queries per second (wall,
whole batch including the workers' start-up) and CPU seconds per query (all processes) per setting, and
whether every query's status, database image and pose agree with the first setting's. Wall times on a shared
machine are noisy: run it on an idle one.

``huge-image`` (issue 16): peak memory and time of reading a huge query photo (datasets/imageio.read_rgb),
shrunk on load to ``image.max_side`` (JPEG reduced-scale decode + INTER_AREA) vs decoded at full size. Each
read runs in a fresh process (peak RSS = its own ``VmHWM``); the import baseline is printed too.

``generate``: time synthetic-building generation. With --scans/--queries only that many scans (36 cutouts
each, written through InLocWriter into a scratch folder that is deleted) and queries are produced; the
per-item medians are extrapolated to the whole preset. Timings are wall-clock on whatever the machine has free
(noisy when shared).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from common import (
    Localizer,
    Query,
    Store,
    add_data,
    add_json,
    add_preset,
    add_presets,
    add_work,
    cpu_s,
    ensure_database,
    get_config,
    maxrss_mib,
    md_header,
    parser,
    read_frames,
    real_queries,
    split_dataset,
    spread,
    synth_subset,
)

STAGES = (
    "load",
    "features",
    "dense_grids",
    "retrieval",
    "matching",
    "grid_io",
    "homography",
    "pnp",
    "pv",
    "points",
    "render",
    "pv_sift",
    "total",
    "cpu",
)
ACC: dict[str, float] = defaultdict(float)


def _localizer_module():
    """The module that defines ``Localizer`` (its globals, e.g. ``extract_grids``, are what the queries call)."""
    return sys.modules[Localizer.__module__]


def _wrap(owner, name: str, key: str, clock=time.perf_counter, acc: dict | None = None) -> None:
    """Replace ``owner.name`` by a version adding its ``clock`` seconds to ``acc[key]`` (default ``ACC``)."""
    fn = getattr(owner, name, None)
    if fn is None:  # this tree has no such hook: the stage reads 0
        print(f"cost.py: no {getattr(owner, '__name__', owner)}.{name} to time ({key} reads 0)", file=sys.stderr)
        return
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
    import inloc.verify.pv as PV

    L = _localizer_module()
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


# -------------------------------------------------------------------------------------------- profile
PROFILE_STAGES = STAGES


def real_data(root: str, db_limit: int | None, n_queries: int, split: str | None = None):
    """(Dataset, queries) of the real frames: a split's database, or every (400 // db_limit)-th frame of 600-999
    (default every 10th); the split's queries, ``n_queries`` evenly spread."""
    qs = real_queries(root)
    if split:
        return split_dataset(split, root, qs), spread(qs, n_queries)
    step = 10 if not db_limit else max(1, 400 // db_limit)
    return read_frames(root, f"600:1000:{step}"), spread(qs, n_queries)


def run_one(a) -> dict:
    """Child process: build (or reuse) one database, localize the queries, return the profile."""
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
        ds, queries = synth_subset(a.building, limit, nq)
    else:
        ds, queries = real_data(a.data, limit, nq, a.real_split)
    db_dir = (
        Path(a.work)
        / f"{a.dataset}{'_' + a.real_split if a.dataset == 'real' and a.real_split else ''}_{a.preset}_{len(ds.database)}"
    )
    if a.dataset == "synth" and a.preset == "default" and a.db_default:
        db_dir, ds, queries = Path(a.db_default), *synth_subset(a.building, None, nq)
    if a.dataset == "real" and a.real_db and Store(a.real_db.format(preset=a.preset)).is_complete:
        db_dir = Path(a.real_db.format(preset=a.preset))  # e.g. an accuracy_real.py database of the same frames
    build_s = ensure_database(ds, cfg, db_dir)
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
    return {
        "dataset": a.dataset,
        "preset": a.preset,
        "n_db": len(loc.db),
        "n_queries": len(queries),
        "top_k": loc.config.retrieval.top_k,
        "rerank_top": loc.config.homography.rerank_top,
        "build_s_per_image": None if build_s is None else build_s / len(loc.db),
        "rss_build_mib": rss_build,
        "rss_peak_mib": maxrss_mib(),
        "median_s": med,
        "top_cost": top,
        "statuses": statuses,
        "note": note,
        "db_dir": str(db_dir),
        "box_ms": box,
        "box_ms_after": box_ms(),
        "steal_pct": steal,
    }


def cmd_profile(a) -> None:
    Path(a.work).mkdir(parents=True, exist_ok=True)
    if a.one:
        a.dataset, a.preset = a.one
        print("RESULT " + json.dumps(run_one(a)), flush=True)
        return
    datasets = [d for d, v in (("synth", a.building), ("real", a.data)) if v]
    if not datasets:
        raise SystemExit("give --building and/or --data")

    trees = [("new", str(Path(__file__).resolve().parents[1] / "src"))]
    if a.old_tree:  # old first: a database it builds is read by the new code too (not always the reverse)
        trees.insert(0, ("old", str(Path(a.old_tree).resolve() / "src")))
    rows = []
    for ds in datasets:
        for preset in a.presets.split(","):
            for run in range(max(1, a.repeat)):
                for code, src in trees:  # old and new back to back: the same machine state for both
                    cmd = [sys.executable, __file__, "profile", "--one", ds, preset] + [
                        x
                        for k, v in vars(a).items()
                        if k not in ("cmd", "func", "one", "presets", "json", "old_tree", "repeat") and v is not None
                        for x in (f"--{k.replace('_', '-')}", str(v))
                    ]
                    env = {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}
                    t = time.perf_counter()
                    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
                    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
                    if proc.returncode != 0 or not line:
                        print(f"{ds}/{preset}/{code}: FAILED (rc {proc.returncode})\n{proc.stderr[-2000:]}", flush=True)
                        continue
                    r = json.loads(line[0][len("RESULT ") :])
                    r["wall_s"], r["code"], r["run"] = time.perf_counter() - t, code, run
                    rows.append(r)
                    m = r["median_s"]
                    print(
                        f"{ds}/{preset}/{code} (run {run + 1}, box {r['box_ms']:.0f} / {r['box_ms_after']:.0f} ms, "
                        f"steal {_pct(r.get('steal_pct'))}): "
                        f"db {r['n_db']}, {r['n_queries']} queries, top-k {r['top_k']}, top cost {r['top_cost']}, "
                        f"peak {r['rss_peak_mib']:.0f} MiB; "
                        + ", ".join(f"{s} {m[s]:.2f}" for s in STAGES)
                        + (f" [{r['note']}]" if r["note"] else ""),
                        flush=True,
                    )
    print(
        "\n"
        + md_header(
            "dataset",
            "preset",
            "code",
            "db / queries",
            *STAGES,
            "top cost",
            "build s/img",
            "RSS after build / peak (MiB)",
            "box ms",
            "steal",
        )
    )
    for r in rows:
        b = "reused" if r["build_s_per_image"] is None else f"{r['build_s_per_image']:.2f}"
        print(
            f"| {r['dataset']} | {r['preset']} | {r['code']} | {r['n_db']} / {r['n_queries']} | "
            + " | ".join(f"{r['median_s'][s]:.2f}" for s in STAGES)
            + f" | {r['top_cost']} | {b} | {r['rss_build_mib']:.0f} / {r['rss_peak_mib']:.0f} | "
            f"{r['box_ms']:.0f} / {r['box_ms_after']:.0f} | {_pct(r.get('steal_pct'))} |"
        )
    if a.repeat > 1:
        _summary(rows)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f} %"


def _summary(rows: list[dict]) -> None:
    """Per (dataset, preset): median total / cpu over the runs per code, and each run's old / new ratio."""
    print(
        "\n"
        + md_header(
            "dataset", "preset", "code", "runs", "total: median (min-max)", "cpu: median", "old / new total per run"
        )
    )
    for key in dict.fromkeys((r["dataset"], r["preset"]) for r in rows):
        mine = [r for r in rows if (r["dataset"], r["preset"]) == key]
        by = {c: {r["run"]: r for r in mine if r["code"] == c} for c in ("old", "new")}
        ratios = [
            by["old"][k]["median_s"]["total"] / by["new"][k]["median_s"]["total"] for k in by["new"] if k in by["old"]
        ]
        for code, runs in by.items():
            if not runs:
                continue
            tot = [r["median_s"]["total"] for r in runs.values()]
            cpu = [r["median_s"]["cpu"] for r in runs.values()]
            rat = (
                ", ".join(f"{x:.2f}" for x in ratios) + f" (median {np.median(ratios):.2f})"
                if ratios and code == "new"
                else ""
            )
            print(
                f"| {key[0]} | {key[1]} | {code} | {len(runs)} | {np.median(tot):.2f} ({min(tot):.2f}-{max(tot):.2f}) | "
                f"{np.median(cpu):.2f} | {rat} |"
            )


# ------------------------------------------------------------------------------------------------ cpu
CPU_STAGES = ("features", "verify_shortlist", "fine_matches", "c2f", "grid_io", "pnp", "pv", "total")


def _answer(q, r) -> dict:
    arr = lambda p, f: None if p is None else np.asarray(getattr(p, f)).tolist()  # noqa: E731
    return dict(
        name=q.name,
        status=r.status,
        db=r.db_name,
        R=arr(r.pose, "R"),
        t=arr(r.pose, "t"),
        cands=[
            (c.db_name, c.n_tentatives, c.n_homography_inliers, c.n_inliers, c.pv_score, arr(c.pose, "t"))
            for c in r.candidates
        ],
        shortlist=[s[0] for s in r.shortlist],
    )


def cmd_cpu(a) -> None:
    import inloc

    L = _localizer_module()
    acc: dict[str, float] = defaultdict(float)
    for owner, name, key in (
        (Localizer, "_features", "features"),
        (Localizer, "_verify_shortlist", "verify_shortlist"),
        (Localizer, "_fine_matches", "fine_matches"),
        (Localizer, "_poses", "pnp"),
        (Localizer, "_densepv", "pv"),
        (Store, "read_grids", "grid_io"),
        (L, "match_coarse_to_fine", "c2f"),
    ):
        _wrap(owner, name, key, clock=time.process_time, acc=acc)  # CPU seconds
    if a.building:
        ds, qs = synth_subset(a.building, None, a.queries)
    elif a.data:
        ds, qs = real_data(a.data, None, a.queries, a.real_split)
    else:
        raise SystemExit("give --building or --data")
    loc = Localizer(a.db, get_config(a.preset).replace(num_threads=1), dataset=ds)
    print("inloc from", Path(inloc.__file__).parent, flush=True)
    loc.localize(qs[0])
    rows, answers = [], []
    for q in qs:
        acc.clear()
        c = time.process_time()
        r = loc.localize(q)
        acc["total"] = time.process_time() - c
        rows.append(dict(acc))
        answers.append(_answer(q, r))
        print(q.name, r.status, {k: round(v, 3) for k, v in acc.items()}, flush=True)
    med = {k: float(np.median([r.get(k, 0.0) for r in rows])) for k in CPU_STAGES}
    print("median CPU s/query:", " ".join(f"{k} {v:.3f}" for k, v in med.items()))
    if a.out:
        Path(a.out).write_text(json.dumps(dict(rows=rows, median=med, answers=answers), indent=1))
    if a.compare:
        old = json.loads(Path(a.compare).read_text())["answers"]
        same = sum(x == y for x, y in zip(old, json.loads(json.dumps(answers))))
        print(f"answers identical to {a.compare}: {same}/{len(answers)}")


# ----------------------------------------------------------------------------------------- throughput
def cmd_throughput(a) -> None:
    from inloc.datasets.inloc_layout import read_inloc_layout
    from inloc.geometry import pose_error

    ds = read_inloc_layout(a.building)
    queries = [Query(q.name, q.image_path, q.camera) for q in ds.queries][: a.queries]
    loc = Localizer(a.db, dataset=ds)
    first = None
    for w in (int(x) for x in a.workers.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            # CPU of this process and its finished children (the workers, once their pool is shut down):
            # steadier than wall time on a box whose speed drifts, though it also grows when the box is slow
            t, cpu = time.perf_counter(), cpu_s(children=True)
            res = loc.localize_batch(queries, Path(tmp) / "r.txt", progress=False, workers=w)
            wall, cpu = time.perf_counter() - t, cpu_s(children=True) - cpu
        same = ""
        if first is None:
            first = res
        else:
            agree = sum(
                (x.status, x.db_name) == (y.status, y.db_name)
                and (x.pose is None or pose_error(x.pose, y.pose)[0] < 1e-6)
                for x, y in zip(res, first)
            )
            same = f"; {agree}/{len(res)} answers identical to workers={a.workers.split(',')[0]}"
        med = np.median([r.timings.get("total", np.nan) for r in res])
        print(
            f"workers {w}: {len(res)} queries in {wall:.1f} s = {len(res) / wall:.2f} queries/s "
            f"(median per-query latency {med:.2f} s; {cpu / len(res):.2f} CPU s per query, all processes){same}",
            flush=True,
        )


# ----------------------------------------------------------------------------------------- huge-image
SRC = str(Path(__file__).resolve().parents[1] / "src")
# VmHWM, not ru_maxrss: Linux carries the parent's ru_maxrss over fork + exec
PEAK = "[int(l.split()[1]) // 1024 for l in open('/proc/self/status') if l.startswith('VmHWM')][0]"
READ = (
    "import sys, time; sys.path.insert(0, {src!r}); from inloc.datasets.imageio import read_rgb; "
    "t = time.perf_counter(); img = read_rgb({path!r}, {max_side}); "
    "print(img.shape[1], img.shape[0], round(time.perf_counter() - t, 2), " + PEAK + ")"
)
BASE = (
    "import sys; sys.path.insert(0, {src!r}); import numpy, cv2, PIL.Image, inloc.datasets.imageio; print(" + PEAK + ")"
)


def cmd_huge_image(a) -> None:
    import cv2

    w, h = (int(v) for v in a.size.split("x"))
    with tempfile.TemporaryDirectory() as d:
        path = str(Path(d) / "huge.jpg")
        rng = np.random.default_rng(0)
        img = cv2.resize(rng.integers(0, 255, (h // 16, w // 16), dtype=np.uint8), (w, h))  # textured, 1 channel
        cv2.imwrite(path, cv2.merge([img, img[::-1], img[:, ::-1]]))
        del img
        base = int(subprocess.check_output([sys.executable, "-c", BASE.format(src=SRC)], text=True))
        print(f"{w}x{h} JPEG; import baseline peak RSS {base} MB")
        for ms in (a.max_side, None):
            out = subprocess.check_output(
                [sys.executable, "-c", READ.format(src=SRC, path=path, max_side=ms)], text=True
            ).split()
            print(
                f"max_side={ms}: decoded {out[0]}x{out[1]} in {out[2]} s, peak RSS {out[3]} MB "
                f"(+{int(out[3]) - base} MB)"
            )


# ------------------------------------------------------------------------------------------- generate
def cmd_generate(a) -> None:
    from inloc.datasets.inloc_layout import InLocWriter
    from inloc.datasets.panorama import cutout_camera, panorama_to_cutouts
    from inloc.datasets.synthetic import build_building, generate, get_preset, make_query_specs, render_query, scan_pano
    from inloc.datasets.synthetic.generate import encode_jpeg, pano_xyz, scan_cloud
    from inloc.geometry import Pose

    cfg = get_preset(a.preset)
    if a.out and not a.scans:
        t, c = time.perf_counter(), time.process_time()
        generate(cfg, a.seed, a.out, overwrite=True, progress=False)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        n_db = sum(1 for _ in Path(a.out, "database/cutouts").rglob("*.jpg"))
        size = sum(p.stat().st_size for p in Path(a.out).rglob("*") if p.is_file()) / 2**20
        print(
            f"{a.preset}: {n_db} cutouts + {cfg.n_queries} queries in {dt:.1f} s wall, {dc:.1f} s CPU "
            f"(all threads), {size:.0f} MiB"
        )
        return
    if not a.scans:
        raise SystemExit("give --out (full generation) or --scans N (a fraction, extrapolated)")
    t = time.perf_counter()
    b = build_building(cfg, a.seed)
    t_build = time.perf_counter() - t
    scans = [(f, s) for f in b.floors for s in f.scans]
    cam = cutout_camera(*cfg.cutout_size, cfg.cutout_fov_deg)
    scratch = Path(tempfile.mkdtemp())
    per_scan, per_render, cpu_scan = [], [], []
    try:
        with InLocWriter(scratch / "out") as w:
            for f, s in scans[:: max(1, len(scans) // a.scans)][: a.scans]:
                t0, c0 = time.perf_counter(), time.process_time()
                rgb, rng = scan_pano(b, f.name, s.scan_id)
                per_render.append(time.perf_counter() - t0)
                P = s.P_after
                xyz = pano_xyz(rng)
                w.add_scan(f.name, f.name, s.scan_id, P, *scan_cloud(rgb, xyz, cfg.cloud_stride))
                f2s = Pose(P[:3, :3], P[:3, 3]).inverse()
                for c in panorama_to_cutouts(rgb, xyz, cam):
                    w.add_cutout(f.name, f.name, s.scan_id, c.yaw, c.pitch, c.rgb, c.xyz, cam, c.pose_in_scan @ f2s)
                per_scan.append(time.perf_counter() - t0)
                cpu_scan.append(time.process_time() - c0)
        t0 = time.perf_counter()
        specs = make_query_specs(
            b.__class__(
                b.config.replace(n_queries=a.queries), b.seed, b.materials, b.mat_index, b.floors, b.query_furniture
            )
        )
        t_place = (time.perf_counter() - t0) / a.queries
        per_q = []
        for s in specs:
            t0 = time.perf_counter()
            encode_jpeg(render_query(b, s).rgb, s.jpeg_quality)
            per_q.append(time.perf_counter() - t0)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    ms, mr, mq = statistics.median(per_scan), statistics.median(per_render), statistics.median(per_q)
    mc = statistics.median(cpu_scan)
    total = t_build + len(scans) * ms + cfg.n_queries * (mq + t_place)
    print(
        f"{a.preset}: {len(b.floors)} floors, {len(scans)} scans = {36 * len(scans)} cutouts, "
        f"{cfg.n_queries} queries; geometry {t_build:.1f} s"
    )
    print(
        f"  per scan (median of {len(per_scan)}): {ms:.2f} s total, {mr:.2f} s panorama render "
        f"({cfg.pano_width}x{cfg.pano_width // 2}), rest = cutouts + .mat/.jpg writes (1 thread); "
        f"{mc:.2f} s CPU"
    )
    print(f"  per query (median of {len(per_q)}): {mq:.2f} s render + {t_place:.2f} s placement")
    print(
        f"  extrapolated single-threaded total: {total / 60:.1f} min wall here; scans alone "
        f"{len(scans) * mc / 60:.1f} min of CPU"
    )


# ----------------------------------------------------------------------------------------------- main
def main() -> None:
    p = parser(__doc__)
    sub = p.add_subparsers(dest="cmd", required=True, metavar="{profile,cpu,throughput,huge-image,generate}")

    s = sub.add_parser("profile", help="per-stage time and peak memory per preset and dataset (old vs new tree)")
    s.add_argument("--building", help="synthetic building (InLoc layout)")
    s.add_argument("--db-default", help="an already built default-preset database of --building (reused)")
    add_data(s, "--rgbd")
    s.add_argument(
        "--real-db",
        help="reuse built databases of the real frames: a path with {preset}, e.g. "
        "/tmp/inloc_real_frames/sparse20_{preset} (their frames must match --db-limit's)",
    )
    add_presets(s, "default,fast,paper")
    s.add_argument("--queries", type=int, default=5)
    s.add_argument("--db-limit", type=int, default=None, help="database subset size (whole scans)")
    s.add_argument("--paper-db-limit", type=int, default=4)
    s.add_argument("--paper-queries", type=int, default=1)
    add_work(s, "/tmp/inloc_profile")
    add_json(s)
    s.add_argument("--real-split", default=None, help="a real-frame split (common.py), e.g. wide0.75")
    s.add_argument("--old-tree", default=None, help="worktree of an earlier commit: run its src too (old vs new)")
    s.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="run every (dataset, preset, code) this many times, "
        "old and new alternating: medians over the runs and the per-run old / new ratios are printed",
    )
    s.add_argument("--one", nargs=2, metavar=("DATASET", "PRESET"), help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_profile)

    s = sub.add_parser("cpu", help="single-thread CPU seconds per stage, and the answers (compare two trees)")
    s.add_argument("--db", required=True)
    s.add_argument("--building", help="InLoc-layout synthetic building (the demo)")
    add_data(s, "--rgbd", help="RGB-D recording root (real frames, queries 300:450:5)")
    s.add_argument("--real-split", default="wide0.75")
    s.add_argument("--queries", type=int, default=10)
    add_preset(s)
    s.add_argument("--out", help="JSON: per-query stage CPU seconds, medians, answers")
    s.add_argument("--compare", help="an earlier --out file: are the answers identical?")
    s.set_defaults(func=cmd_cpu)

    s = sub.add_parser("throughput", help="batch queries/s in one process vs on worker processes")
    s.add_argument("--db", required=True)
    s.add_argument("--building", required=True, help="InLoc-layout folder whose query/ images are localized")
    s.add_argument("--workers", default="1,2")
    s.add_argument("--queries", type=int, default=None)
    s.set_defaults(func=cmd_throughput)

    s = sub.add_parser("huge-image", help="peak memory / time of reading a huge query photo")
    s.add_argument("--size", default="12000x9000")
    s.add_argument("--max-side", type=int, default=1600)
    s.set_defaults(func=cmd_huge_image)

    s = sub.add_parser("generate", help="time synthetic-building generation (full, or a fraction extrapolated)")
    s.add_argument("--preset", default="demo")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", help="full generation into this folder (overwritten)")
    s.add_argument("--scans", type=int, help="time only this many scans and extrapolate")
    s.add_argument("--queries", type=int, default=8)
    s.set_defaults(func=cmd_generate)

    a = p.parse_args()
    a.func(a)


if __name__ == "__main__":
    main()
