"""The paper's ablation (Table 1 / Figure 5) on a dataset: builds the database if needed, runs every row.

Synthetic building (InLoc layout, queries with reference poses in query/):
    python benchmarks/ablation.py --inloc data/demo --db /tmp/demo_db --out /tmp/ablation_demo
Real RGB-D frames (temporal split: database = one stretch, queries = another):
    python benchmarks/ablation.py --rgbd /work/shared/data/7scenes-redkitchen --db-frames 300:700:4 \
        --query-frames 700:1000:15 --db /tmp/rk_db --out /tmp/ablation_rk
Prints the table (also OUT/table.md) and the per-row wall time per query.
"""

from __future__ import annotations

import time

from common import add_preset, add_set, apply_sets, ensure_database, get_config, parser
from inloc.baselines.ablation import ROWS, run_ablation
from inloc.datasets.source import load_source, make_spec


def main() -> None:
    p = parser(__doc__)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--inloc", help="InLoc-layout folder with query/ and query/reference_poses.txt")
    src.add_argument("--rgbd", help="RGB-D frames folder (7-Scenes style)")
    p.add_argument("--db-frames", default="300:700:4", help="rgbd: database frames START:STOP:STEP")
    p.add_argument("--query-frames", default="700:1000:15", help="rgbd: query frames START:STOP:STEP")
    p.add_argument("--db", required=True, help="database folder (built here if not complete)")
    p.add_argument("--out", required=True)
    add_preset(p)
    add_set(p)
    p.add_argument("--rows", nargs="+", choices=ROWS)
    p.add_argument("--limit", type=int)
    a = p.parse_args()

    cfg = apply_sets(get_config(a.preset), a.set)
    if a.inloc:
        spec = make_spec(a.inloc)
        ds = load_source(spec)
        queries = ds.queries
    else:
        spec = make_spec(a.rgbd, kind="rgbd", frames=a.db_frames)
        queries = load_source(make_spec(a.rgbd, kind="rgbd", frames=a.query_frames), as_queries=True).queries
        ds = None
    queries = [q for q in queries if q.pose is not None][: a.limit]
    ref = {q.name: q.pose for q in queries}
    floors = {q.name: q.floor for q in queries if q.floor}
    t_build = ensure_database(spec, cfg, a.db) or 0.0
    t = time.perf_counter()
    res = run_ablation(a.db, queries, ref, a.out, cfg, floors, a.rows, dataset=ds, progress=False)
    print(res.table)
    print(
        f"\n{len(queries)} queries; build {t_build:.0f} s; ablation {time.perf_counter() - t:.0f} s; "
        "database-side baselines: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.extra.items() if isinstance(v, float))
    )
    for e in res.extra["errors"]:
        print("error:", e)
    print(f"-> {res.out_dir}")


if __name__ == "__main__":
    main()
