"""CPU seconds per query per stage, one thread, and the answers, to compare two source trees (issue 13).

    PYTHONPATH=src python benchmarks/query_cpu.py --building /tmp/demo --db /tmp/demo_db --queries 10 --out new.json
    PYTHONPATH=src python benchmarks/query_cpu.py --rgbd /work/shared/data/7scenes-redkitchen --real-split wide0.75 \\
        --db /tmp/rf/wide0.75_default --queries 10 --out new.json [--compare old.json]

Run it once per tree (``PYTHONPATH=<tree>/src``; this file only needs ``benchmarks/profile.py`` beside it) on
the same database and queries. CPU time (``time.process_time``, the whole process at ``num_threads`` = 1) is the
figure that stays comparable on a shared machine; wall time is not printed. Stages are measured by wrapping the
Localizer's stage methods (benchmark-only instrumentation): ``features``, ``verify_shortlist`` (coarse matching
+ homographies of the shortlist), ``fine_matches`` (coarse-to-fine matching of the candidates, database grid
reads included), ``pnp``, ``pv``; inside them ``c2f`` (``match_coarse_to_fine``) and ``grid_io``
(``Store.read_grids``: every database grid read, coarse-only ones of the shortlist too). The first query runs
once untimed (page cache, caches). ``--compare``: whether every answer (status, database image, pose bit for
bit, every candidate's counts, PV score and position, the shortlist) equals that of an earlier ``--out`` file.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # benchmarks/profile.py is named like the stdlib ``profile`` module: do not shadow it

ACC: dict[str, float] = defaultdict(float)


def _answer(q, r) -> dict:
    arr = lambda p, f: None if p is None else np.asarray(getattr(p, f)).tolist()  # noqa: E731
    return dict(name=q.name, status=r.status, db=r.db_name, R=arr(r.pose, "R"), t=arr(r.pose, "t"),
                cands=[(c.db_name, c.n_tentatives, c.n_homography_inliers, c.n_inliers, c.pv_score,
                        arr(c.pose, "t")) for c in r.candidates],
                shortlist=[s[0] for s in r.shortlist])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", required=True)
    ap.add_argument("--building", help="InLoc-layout synthetic building (the demo)")
    ap.add_argument("--rgbd", help="RGB-D recording root (real frames, queries 300:450:5)")
    ap.add_argument("--real-split", default="wide0.75")
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--out", help="JSON: per-query stage CPU seconds, medians, answers")
    ap.add_argument("--compare", help="an earlier --out file: are the answers identical?")
    a = ap.parse_args()

    spec = importlib.util.spec_from_file_location("inloc_bench_profile", Path(__file__).parent / "profile.py")
    prof = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(prof)
    import inloc
    import inloc.localizer as L
    from inloc.config import get_config
    from inloc.store import Store

    for owner, name, key in ((L.Localizer, "_features", "features"), (L.Localizer, "_verify_shortlist",
                             "verify_shortlist"), (L.Localizer, "_fine_matches", "fine_matches"),
                             (L.Localizer, "_poses", "pnp"), (L.Localizer, "_densepv", "pv"),
                             (Store, "read_grids", "grid_io"), (L, "match_coarse_to_fine", "c2f")):
        prof._wrap(owner, name, key, clock=time.process_time, acc=ACC)  # CPU seconds, this script's ACC
    if a.building:
        ds, qs = prof.synth_data(a.building, None, a.queries)
    elif a.rgbd:
        ds, qs = prof.real_data(a.rgbd, None, a.queries, a.real_split)
    else:
        ap.error("give --building or --rgbd")
    loc = L.Localizer(a.db, get_config(a.preset).replace(num_threads=1), dataset=ds)
    print("inloc from", Path(inloc.__file__).parent, flush=True)
    loc.localize(qs[0])
    rows, answers = [], []
    for q in qs:
        ACC.clear()
        c = time.process_time()
        r = loc.localize(q)
        ACC["total"] = time.process_time() - c
        rows.append(dict(ACC))
        answers.append(_answer(q, r))
        print(q.name, r.status, {k: round(v, 3) for k, v in ACC.items()}, flush=True)
    keys = ("features", "verify_shortlist", "fine_matches", "c2f", "grid_io", "pnp", "pv", "total")
    med = {k: float(np.median([r.get(k, 0.0) for r in rows])) for k in keys}
    print("median CPU s/query:", " ".join(f"{k} {v:.3f}" for k, v in med.items()))
    if a.out:
        Path(a.out).write_text(json.dumps(dict(rows=rows, median=med, answers=answers), indent=1))
    if a.compare:
        old = json.loads(Path(a.compare).read_text())["answers"]
        same = sum(x == y for x, y in zip(old, json.loads(json.dumps(answers))))
        print(f"answers identical to {a.compare}: {same}/{len(answers)}")


if __name__ == "__main__":
    main()
