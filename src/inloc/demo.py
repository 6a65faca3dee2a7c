"""`inloc demo`: the whole pipeline on a generated building, end to end."""

from __future__ import annotations

import os
import time
from pathlib import Path

from .build import build_database
from .config import Config
from .datasets.inloc_layout import read_inloc_layout
from .datasets.model import Query
from .datasets.synthetic import generate
from .evaluation.metrics import evaluate, format_table
from .evaluation.plots import plot_recall_curves
from .evaluation.report import write_report
from .localizer import Localizer
from .results import LocalizationResult


def retrieval_only(results: list[LocalizationResult], loc: Localizer) -> dict:
    """The 'retrieval alone' baseline: the pose of the top-1 shortlisted database image."""
    db = loc.dataset.db_by_name()
    return {r.query: (db[r.shortlist[0][0]].pose if r.shortlist else None) for r in results}


def run_demo(
    out: Path, building: str = "demo", seed: int = 0, config: Config | None = None, workers: int | None = None
) -> dict:
    """``workers``: local processes for the build and the batch (default: the CPU cores, at most 4)."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bdir = out / "building"
    if not bdir.is_dir():
        print(f"[1/5] generating the synthetic '{building}' building -> {bdir}")
        generate(building, seed, bdir)
    else:
        print(f"[1/5] reusing {bdir}")
    print(f"[2/5] building the database -> {out / 'db'}")
    workers = workers or max(1, min(4, os.cpu_count() or 1))
    build_database(bdir, config or "default", out / "db", workers=workers)
    ds = read_inloc_layout(bdir)
    loc = Localizer(out / "db", dataset=ds)
    print(f"[3/5] localizing {len(ds.queries)} queries")
    queries = [Query(q.name, q.image_path, q.camera) for q in ds.queries]  # the localizer never sees poses
    res = loc.localize_batch(queries, out / "results.txt", workers=workers)
    ref = ds.reference_poses()
    floors = {q.name: q.floor for q in ds.queries if q.floor}
    print("[4/5] evaluation")
    ecfg = loc.config.evaluation
    reports = {
        "retrieval top-1": evaluate(retrieval_only(res, loc), ref, floors, ecfg),
        f"inloc ({loc.config.name}), all answers": evaluate({r.query: r.pose for r in res}, ref, floors, ecfg),
        f"inloc ({loc.config.name})": evaluate(
            {r.query: (r.pose if r.localized else None) for r in res}, ref, floors, ecfg
        ),
    }
    for name, rep in reports.items():
        print(f"\n== {name}\n{format_table(rep)}")
    plot_recall_curves(reports, out / "recall.png")
    print("[5/5] report")
    page = write_report(res, loc, ref, floors, out / "report", methods=reports)
    times = sorted(r.timings.get("total", 0.0) for r in res)
    print(f"\nmedian time per query: {times[len(times) // 2]:.2f} s; total demo time {time.perf_counter() - t0:.0f} s")
    print(f"report: {page}")
    return reports
