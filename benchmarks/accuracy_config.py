"""How accurate (and how costly) is a config variant? Every query on one database, one process (issue 13's
ablations).

    python benchmarks/accuracy_config.py --db /tmp/rf/wide0.75_default --real-split wide0.75 \
        [--data /work/shared/data/7scenes-redkitchen] "" "homography.early_top=10" ...
    python benchmarks/accuracy_config.py --db /tmp/wt15_demo/db --building /tmp/wt15_demo/building "" ...
    python benchmarks/accuracy_config.py --db DB72 --building B --db-limit 72 --preset fast "" ...

Each positional argument is one variant: comma-separated KEY=JSON overrides of ``--preset`` (the current
defaults, not the database's build-time config; "" = the preset itself). Real: the 30 queries of
the real-frame splits (common.py; frames 300-449 every 5th) against a database of its ``--real-split`` (build it
with accuracy_real.py); synthetic: the building's queries (``--db-limit``: those of the floors of its first N
cutouts, as ``cost.py profile``). Prints per variant: queries within (5 cm, 5 deg), (0.25 m, 10 deg), (0.5 m,
10 deg) among the LOCALIZED ones, how many are localized, how many of those are wrong (outside 0.5 m / 10 deg),
median wall / CPU seconds per query and median shortlisted images verified. ``--out DIR`` keeps each variant's
per-query answers as JSON.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from common import (
    KITCHEN,
    Localizer,
    add_data,
    add_preset,
    get_config,
    parse_value,
    parser,
    query_centres,
    real_queries,
    split_source,
    synth_subset,
)
from inloc.geometry import pose_error


def main() -> None:
    p = parser(__doc__)
    p.add_argument("variants", nargs="*", default=[""])
    p.add_argument("--db", required=True)
    p.add_argument("--building", help="synthetic InLoc-layout building (else real frames)")
    p.add_argument("--db-limit", type=int, default=None)
    add_data(p, "--rgbd", default=KITCHEN)
    p.add_argument("--real-split", default="wide0.75")
    add_preset(p)
    p.add_argument("--out", default=None)
    a = p.parse_args()
    if a.building:
        src, qs = synth_subset(a.building, a.db_limit, None)
    else:
        qs = real_queries(a.data)
        src, _ = split_source(a.real_split, a.data, centres=query_centres(qs))
    ref = {q.name: q.pose for q in qs}
    for spec in a.variants:
        over = {k: parse_value(v) for k, v in (kv.split("=", 1) for kv in spec.split(",") if kv)}
        loc = Localizer(a.db, get_config(a.preset).replace(**over), dataset=src)
        loc.localize(qs[0])  # warm the caches
        res, cpu = [], []
        for q in qs:
            c = time.process_time()
            res.append(loc.localize(q))
            cpu.append(time.process_time() - c)
        err = {r.query: pose_error(ref[r.query], r.pose) if r.pose is not None else (np.inf, np.inf) for r in res}
        done = [r for r in res if r.localized]
        within = lambda m, d: sum(err[r.query][0] <= m and err[r.query][1] <= d for r in done)  # noqa: E731
        print(
            f"{spec or a.preset}: 5cm5deg {within(0.05, 5)} .25m10deg {within(0.25, 10)} .5m10deg "
            f"{within(0.5, 10)} localized {len(done)} wrong {len(done) - within(0.5, 10)} / {len(res)} | median "
            f"wall {np.median([r.timings.get('total', np.nan) for r in res]):.2f} cpu {np.median(cpu):.2f} | "
            f"verified {np.median([r.evidence.get('n_verified', 0) for r in res]):.0f}",
            flush=True,
        )
        if a.out:
            Path(a.out).mkdir(parents=True, exist_ok=True)
            name = (spec or a.preset).replace("=", "-").replace(",", "_").replace("/", "_")
            json.dump(
                {
                    r.query: [r.status, r.db_name, list(err[r.query]) if r.pose is not None else None, r.reason]
                    for r in res
                },
                open(Path(a.out) / f"{name}.json", "w"),
                indent=0,
            )


if __name__ == "__main__":
    main()
