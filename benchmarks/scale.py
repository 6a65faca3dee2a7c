"""Scale sweep: build cost, disk size, query time and retrieval recall as the database grows (issue 9, part 3).

    python benchmarks/scale.py --building /tmp/demo --full-db /tmp/demo_db [--sizes 36,72,144,288,432] \
        [--queries 5] [--fresh-build 36] [--work /tmp/inloc_scale] [--plot benchmarks/scale.png]
    python benchmarks/scale.py --generate tiny --floors 1,2,4 ...   (buildings generated here, see below)

Growing databases are the first whole scans of a synthetic building in order (floor by floor: a growing
building), so a fixed query set (the queries of the first floor) always has its place mapped while more and
more (similar-looking) floors are added. Two ways to get the per-image features:
  * ``--full-db``: an already built database of the whole building (``inloc build``): each smaller
    database is built by ``build_database`` on the subset with a ``map_shards`` that reads the already
    computed per-image records instead of recomputing them (per-image features do not depend on the rest of
    the database). The DenseVLAD vocabulary of the full database is reused; the PCA-whitening and the index
    are re-fit on each subset, as a real build of that subset would. Build time per image is then measured
    by one fresh build of ``--fresh-build`` images.
  * ``--generate PRESET --floors a,b,c``: one synthetic building per floor count (``n_query_floors``),
    built from scratch (slow here: ~20 s CPU per tiny floor to generate + the build).
Disk size: the dense feature shards (float32) vs the same records binarized (``dense.binarize``, written to
a scratch store) + the global index. Query time: full Localizer (config of the full database) on the fixed
queries, median. Retrieval recall@N: ``inloc.retrieval.evaluate.retrieval_recall`` (co-visibility ground truth)
over those queries (``--recall-all``: all queries of the first floor, retrieval only). Query cost must grow sub-linearly with database size (retrieval index + fixed top-k
shortlist); the plot (PNG) shows it against the linear trend through the smallest size.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from common import (
    Config,
    Dataset,
    Localizer,
    Store,
    add_json,
    add_work,
    build_database,
    dir_bytes,
    ensure_building,
    ensure_database,
    growing_subset,
    parser,
)

STAGES = ("features", "retrieval", "matching", "homography", "pnp", "pv", "total", "cpu")  # cpu: process CPU s


def reuse_mapper(full_store, full_index: dict[str, int], shard_size: int, binarize_to=None):
    """A ``map_shards`` that reads each image's records from an already built store."""
    from inloc.features.binarize import binarize
    from inloc.features.grids import for_storage

    def mapper(tasks, config, describer):
        for i, imgs in tasks:
            recs = []
            for d in imgs:
                k = full_index[d.name]
                g = full_store.read_grids(k)
                if binarize_to is not None:
                    g.coarse = binarize(g.coarse, binarize_to)
                    g.fine = binarize(g.fine, binarize_to)
                g = for_storage(g, config.dense.storage_dtype)
                recs.append((d.name, g, full_globals[k], full_store.read_fine_xyz(k)))
            yield i, recs

    raws = []
    j = 0
    while full_store.shard_path(j).is_file():  # raw global descriptors, in index order
        raws.append(full_store.read_shard_globals(j)[1])
        j += 1
    full_globals = np.concatenate(raws)
    return mapper


def recall_at(shortlists: dict, positives: dict, db_names: set, Ns) -> dict:
    """recall@N over the queries with >= 1 positive in this database (co-visibility ground truth)."""
    ranks = []
    for q, short in shortlists.items():
        pos = positives[q] & db_names
        if pos:
            hits = [k for k, n in enumerate(short) if n in pos]
            ranks.append(hits[0] + 1 if hits else None)
    rec = {int(N): sum(r is not None and r <= N for r in ranks) / len(ranks) if ranks else 0.0 for N in Ns}
    return {"recall": rec, "n_queries": len(ranks)}


def shortlist(loc, q) -> list[str]:
    """Retrieval only: the Localizer's top-k database names for one query."""
    return [name for _, name, _ in loc.shortlist(q)]


def measure(loc, queries, recall_queries=()) -> dict:
    """Median stage times of full localizations of ``queries``; shortlists of those + ``recall_queries``."""
    times = []
    shortlists = {}
    for q in queries:
        c = time.process_time()
        r = loc.localize(q)
        times.append({**r.timings, "cpu": time.process_time() - c})
        shortlists[q.name] = [n for n, _ in r.shortlist]
    for q in recall_queries:
        if q.name not in shortlists:
            shortlists[q.name] = shortlist(loc, q)
    return {s: float(np.median([t.get(s, np.nan) for t in times])) for s in STAGES}, shortlists


def sweep_reuse(a) -> list[dict]:
    from inloc.datasets.inloc_layout import read_inloc_layout
    from inloc.retrieval.evaluate import CovisibilityGT

    full = Store(a.full_db)
    full.require_complete()
    cfg: Config = full.read_config()
    shard_size = int(full.read_json(full.root / "build.json")["shard_size"])
    full_index = {r["name"]: i for i, r in enumerate(full.read_names())}
    ds = read_inloc_layout(a.building)
    f0 = ds.database[0].floor
    rqueries = [q for q in ds.queries if q.floor == f0 and q.pose is not None]
    queries = [rqueries[i] for i in np.linspace(0, len(rqueries) - 1, min(a.queries, len(rqueries))).astype(int)]
    if not a.recall_all:
        rqueries = queries
    # co-visibility ground truth once, on the queries' floor (other floors hold no positive by definition)
    gt = CovisibilityGT(Dataset(ds.name, [d for d in ds.database if d.floor == f0]), cfg.retrieval.gt)
    positives = {q.name: {gt.db[i].name for i in np.flatnonzero(gt.positives(q))} for q in rqueries}
    work = Path(a.work)
    rows = []
    mapper = reuse_mapper(full, full_index, shard_size)
    bin_mapper = reuse_mapper(full, full_index, shard_size, binarize_to=cfg.dense.binary_threshold)
    for n in [int(v) for v in a.sizes.split(",")]:
        sub = growing_subset(ds, n)
        out = work / f"db_{len(sub.database)}"
        if not Store(out).is_complete:
            shutil.rmtree(out, ignore_errors=True)
            out.mkdir(parents=True)
            if cfg.retrieval.method == "densevlad":
                shutil.copy(full.describer_path, out / "describer.h5")  # vocabulary reused (see doc)
            t = time.perf_counter()
            build_database(sub, cfg, out, shard_size=shard_size, progress=False, map_shards=mapper)
            assemble_s = time.perf_counter() - t
        else:
            assemble_s = float("nan")
        bdir = work / f"bin_{len(sub.database)}"
        if not Store(bdir).is_complete:
            shutil.rmtree(bdir, ignore_errors=True)
            bdir.mkdir(parents=True)
            if cfg.retrieval.method == "densevlad":
                shutil.copy(full.describer_path, bdir / "describer.h5")
            bcfg = Config.from_dict(cfg.to_dict())
            bcfg.dense.binarize = True
            build_database(sub, bcfg, bdir, shard_size=shard_size, progress=False, map_shards=bin_mapper)
        qcfg = Config.from_dict(cfg.to_dict())
        if a.top_k:
            qcfg.retrieval.top_k = a.top_k
        loc = Localizer(out, qcfg, dataset=sub)
        med, shortlists = measure(loc, queries, rqueries)
        rr = recall_at(shortlists, positives, {d.name for d in sub.database}, (1, 5, 10, 20, 50, 100))
        row = {
            "n_db": len(sub.database),
            "floors": sorted({d.floor for d in sub.database}),
            "dtype": cfg.dense.storage_dtype,
            "disk_float_mib": dir_bytes(out / "features") / 2**20,
            "disk_binary_mib": dir_bytes(bdir / "features") / 2**20,
            "disk_total_float_mib": dir_bytes(out) / 2**20,
            "assemble_s": assemble_s,
            "query_median_s": med,
            "recall": {str(k): v for k, v in rr["recall"].items()},
            "n_queries_eval": rr["n_queries"],
            "n_queries": len(queries),
            "n_recall_queries": len(rqueries),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
        loc.store.close()
    if a.fresh_build:
        sub = growing_subset(ds, a.fresh_build)
        out = work / f"fresh_{len(sub.database)}"
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        build_database(sub, cfg, out, shard_size=shard_size, progress=False)
        s = time.perf_counter() - t
        print(
            json.dumps(
                {"fresh_build_images": len(sub.database), "build_s": s, "build_s_per_image": s / len(sub.database)}
            ),
            flush=True,
        )
        for r in rows:
            r["build_s_per_image"] = s / len(sub.database)
    return rows


def sweep_generate(a) -> list[dict]:
    """One building per floor count, generated and built here (small presets only)."""
    rows = []
    for nf in [int(v) for v in a.floors.split(",")]:
        bdir = ensure_building(Path(a.work) / f"{a.generate}_{nf}f", a.generate, seed=0, n_query_floors=nf)
        full = Path(a.work) / f"{a.generate}_{nf}f_db"
        bs = ensure_database(bdir, "default", full)  # None: reused (no build time)
        sub = argparse.Namespace(
            **{
                **vars(a),
                "building": str(bdir),
                "full_db": str(full),
                "sizes": "100000000",
                "fresh_build": None,
                "work": str(Path(a.work) / f"sweep_{nf}f"),
            }
        )
        r = sweep_reuse(sub)[0]
        r["build_s_per_image"] = None if bs is None else bs / r["n_db"]
        rows.append(r)
    return rows


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.array([r["n_db"] for r in rows], float)
    q = np.array([r["query_median_s"]["total"] for r in rows])
    ret = np.array([r["query_median_s"]["retrieval"] for r in rows])
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(n, q, "o-", label="query time (median, s)")
    ax[0].plot(n, q[0] * n / n[0], "k--", lw=0.8, label="linear from smallest")
    cpu = np.array([r["query_median_s"].get("cpu", np.nan) for r in rows], float)
    ax[0].plot(n, cpu, "^-", label="query CPU time (median, s)")
    ax[0].plot(n, ret, "s-", label="retrieval stage (s)")
    ax[0].set_xlabel("database images")
    ax[0].set_ylabel("seconds")
    ax[0].set_ylim(0, max(np.nanmax(np.r_[q, cpu]) * 1.4, 1e-3))
    ax[0].legend()
    ax[0].set_title("query cost vs database size")
    ax[1].plot(n, [r["disk_float_mib"] for r in rows], "o-", label=f"dense features {rows[0].get('dtype', 'float')}")
    ax[1].plot(n, [r["disk_binary_mib"] for r in rows], "o-", label="dense features binarized")
    ax[1].set_xlabel("database images")
    ax[1].set_ylabel("MiB on disk")
    ax[1].legend()
    ax[1].set_title("database size")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"plot: {path}")


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--building", help="synthetic building (InLoc layout) whose scans are added in order")
    p.add_argument("--full-db", help="a complete database of --building (per-image features are reused)")
    p.add_argument("--sizes", default="36,72,144,288,432", help="database sizes (cutouts; whole scans)")
    p.add_argument("--generate", help="synthetic preset to generate one building per --floors count")
    p.add_argument("--floors", default="1,2")
    p.add_argument("--queries", type=int, default=5)
    p.add_argument(
        "--top-k",
        type=int,
        default=None,
        help="retrieval shortlist for the query timing (default: the full database's config)",
    )
    p.add_argument(
        "--recall-all",
        action="store_true",
        help="retrieval recall over ALL queries of the first floor (retrieval only for those not timed)",
    )
    p.add_argument("--fresh-build", type=int, default=None, help="time one real build of this many images")
    add_work(p, "/tmp/inloc_scale")
    p.add_argument("--plot", default=str(Path(__file__).parent / "scale.png"))
    add_json(p)
    p.add_argument("--replot", help="only redraw --plot from a --json file of an earlier run")
    a = p.parse_args()
    if a.replot:
        return plot(json.loads(Path(a.replot).read_text()), a.plot)
    if a.generate:
        rows = sweep_generate(a)
    elif a.building and a.full_db:
        rows = sweep_reuse(a)
    else:
        raise SystemExit("give --building and --full-db, or --generate PRESET --floors ...")
    print(
        "\n| db images | floors | build s/img | dense features float16/32 / binarized (MiB) | MiB/img float / bin "
        "| query s (median) | query CPU s | retrieval s | matching s | recall@1/5/10/20 (%) | queries with a positive |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        b = r.get("build_s_per_image")
        rc = r["recall"]
        print(
            f"| {r['n_db']} | {','.join(r['floors'])} | {'-' if b is None else f'{b:.2f}'} | "
            f"{r['disk_float_mib']:.0f} / {r['disk_binary_mib']:.0f} | "
            f"{r['disk_float_mib'] / r['n_db']:.2f} / {r['disk_binary_mib'] / r['n_db']:.3f} | "
            f"{r['query_median_s']['total']:.2f} | {r['query_median_s'].get('cpu', float('nan')):.2f} | "
            f"{r['query_median_s']['retrieval']:.4f} | "
            f"{r['query_median_s']['matching']:.2f} | "
            + " / ".join(f"{100 * rc.get(k, 0):.0f}" for k in ("1", "5", "10", "20"))
            + f" | {r['n_queries_eval']} |"
        )
    if len(rows) >= 2:
        n0, n1 = rows[0]["n_db"], rows[-1]["n_db"]
        q0, q1 = rows[0]["query_median_s"]["total"], rows[-1]["query_median_s"]["total"]
        e = np.log(q1 / q0) / np.log(n1 / n0) if q0 > 0 and n1 > n0 else float("nan")
        print(f"query time x{q1 / q0:.2f} for database x{n1 / n0:.1f}: growth exponent {e:.2f} (1 = linear)")
        ex = 10_080
        print(
            f"extrapolated to InLoc's {ex} cutouts (NOT measured): dense features "
            f"{rows[-1]['disk_float_mib'] / n1 * ex / 1024:.1f} GiB float, "
            f"{rows[-1]['disk_binary_mib'] / n1 * ex / 1024:.2f} GiB binarized"
            + (
                f", build {rows[-1]['build_s_per_image'] * ex / 3600:.1f} h single-process"
                if rows[-1].get("build_s_per_image")
                else ""
            )
        )
        plot(rows, a.plot)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
