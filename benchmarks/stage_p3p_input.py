"""P3P input on an InLoc-layout building: `default` with every fine tentative vs the homography inliers only.

    inloc synth ... --out DIR  (or generate(get_preset("tiny").replace(n_queries=30), 0, DIR))
    inloc build DIR --out DB
    python benchmarks/stage_p3p_input.py DIR DB [--queries 12] [--work /tmp/p3p]

Localizes the first ``--queries`` queries with ``pnp.input`` = tentatives and = homography_inliers (same
database: a query-time switch) and prints, per setting, how many localized answers and how many best poses
(localized or rejected) are within (5 cm, 5 deg) / (0.25 m, 10 deg) / (0.5 m, 10 deg) of the reference.
Logs go to ``--work`` (a rerun resumes).
"""

from __future__ import annotations

from pathlib import Path

from common import Localizer, Query, add_work, get_config, parser
from inloc.datasets.inloc_layout import read_inloc_layout
from inloc.geometry import pose_error

BOUNDS = ((0.05, 5.0), (0.25, 10.0), (0.5, 10.0))


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("building")
    ap.add_argument("db")
    ap.add_argument("--queries", type=int, default=12)
    add_work(ap, "/tmp/inloc_p3p_input")
    a = ap.parse_args()
    ds = read_inloc_layout(a.building)
    qs = ds.queries[: a.queries]
    ref = {q.name: q.pose for q in qs}
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    for value in ("tentatives", "homography_inliers"):
        loc = Localizer(a.db, get_config("default").replace(**{"pnp.input": value}))
        res = loc.localize_batch(
            [Query(q.name, q.image_path, q.camera) for q in qs],
            work / f"{value}.txt",
            work / f"{value}.log.jsonl",
            progress=False,
        )
        err = {r.query: pose_error(ref[r.query], r.pose) if r.pose is not None else (float("inf"), 180.0) for r in res}
        within = lambda m, d, only_loc: sum(  # noqa: E731
            1 for r in res if (r.localized or not only_loc) and err[r.query][0] <= m and err[r.query][1] <= d
        )
        print(
            f"{value}: {len(res)} queries; localized {sum(r.localized for r in res)}, rejected "
            f"{sum(r.status == 'rejected' for r in res)}, failed {sum(r.status == 'failed' for r in res)}; "
            f"localized within {[within(m, d, True) for m, d in BOUNDS]}, any best pose within "
            f"{[within(m, d, False) for m, d in BOUNDS]} of (5cm,5deg), (.25m,10deg), (.5m,10deg)",
            flush=True,
        )


if __name__ == "__main__":
    main()
