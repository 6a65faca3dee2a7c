"""How accurate is the whole Localizer on real frames? 7-Scenes redkitchen RGB-D frames (issue 9, part 1).

    python benchmarks/accuracy_real.py --data /work/shared/data/7scenes-redkitchen \
        [--splits dense,sparse10,sparse20,wide0.75,wide1.0] [--presets default,fast] \
        [--db-frames 600:1000] [--query-frames 300:450:5] [--max-queries N] [--work /tmp/rf] \
        [--baselines global_sparse,global_sparse_pv] [--set pnp.input=homography_inliers] [--json out.json]

Splits (defined once in common.py; the default): database = frames 600-999, queries = frames 300-449 every 5th (30). Why: the two stretches
are disjoint in time (>= 150 frames apart: no neighbouring, near-identical frames), yet the camera revisits
the same kitchen, so every query has database views of its surface; the query cameras are 0.3-1.0 m from
the nearest database camera (median 0.75 m), i.e. a relocalisation, not a tracking test.
  dense     every 2nd database frame (200)
  sparseK   every K-th database frame (K = 10: 40, K = 20: 20): InLoc's scans are sparse on purpose
  wideD     only the database frames (every ``--wide-step``-th of 600-999) whose camera centre is >= D m
            from EVERY query camera (D = 0.75: 126 of every 2nd, D = 1.0: 67): the hard split
Dense/sparse databases are built from a ``SourceSpec(kind="rgbd", frames=...)``; a wide one from an in-memory
Dataset (read_rgbd_frames' database, filtered), passed to both ``build_database`` and ``Localizer``.
Calibration: SEVEN_SCENES_KINECT (colour fx 532.57 fy 531.54, depth registered into colour with the
published offset); queries are the colour-camera poses of the frames (``as_queries=True``).

DensePV points: ``pv.point_source = "nearby"`` (default/fast presets) fuses the registered point clouds of
the candidate's own frame and of the other DATABASE frames whose camera centre lies within
``pv.nearby_radius_m`` (1.5 m) of the candidate pose (closest first, at most ``pv.max_scans`` = 8); query
frames never contribute (the Localizer only knows the database of its store).

Reported per (split, preset): recall at (5 cm, 5 deg), (0.25 m, 10 deg), (0.5 m, 10 deg), (1 m, 10 deg)
over ALL queries (rejected and failed queries count as misses), medians (failures = inf), and how many
returned poses are wrong (outside ``--correct``) among the "localized" answers vs among the rejected ones.
Databases and logs are cached in ``--work`` (a rerun resumes). Times are wall seconds on whatever machine
runs it: on a shared box they are noisy; medians are printed.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from common import (
    DB_FRAMES,
    QUERY_FRAMES,
    SPLITS,
    WIDE_STEP,
    Dataset,
    Localizer,
    add_data,
    add_json,
    add_max_queries,
    add_presets,
    add_set,
    add_work,
    ensure_database,
    get_config,
    parse_sets,
    parser,
    read_frames,
    split_source,
    spread,
)
from inloc.evaluation.metrics import evaluate
from inloc.geometry import pose_error

THRESHOLDS = ((0.05, 5.0), (0.25, 10.0), (0.5, 10.0), (1.0, 10.0))
STAGES = ("load", "features", "retrieval", "matching", "homography", "pnp", "pv", "total")


def nearest_db_distance(loc: Localizer, query_centres: np.ndarray) -> float:
    C = np.array([d.pose.center for d in loc.db])
    return float(np.median(np.linalg.norm(query_centres[:, None] - C[None], axis=2).min(axis=1)))


def summarize(results, queries, correct: tuple[float, float]) -> dict:
    ref = {q.name: q.pose for q in queries}
    rep = evaluate({r.query: r.pose for r in results if r.localized}, ref)
    anyp = evaluate({r.query: r.pose for r in results if r.pose is not None}, ref)  # rejected ones too
    err = {r.query: pose_error(ref[r.query], r.pose) if r.pose is not None else (np.inf, np.inf) for r in results}
    ok = {k: e[0] <= correct[0] and e[1] <= correct[1] for k, e in err.items()}
    st = [r.status for r in results]
    rows = {r.query: r.status for r in results}
    pos = np.array([r.position_m for r in rep.rows])
    rot = np.array([r.rotation_deg for r in rep.rows])
    recall = {f"{d:g}m,{a:g}deg": float(np.mean((pos <= d) & (rot <= a))) for d, a in THRESHOLDS}
    pos_a = np.array([r.position_m for r in anyp.rows])
    rot_a = np.array([r.rotation_deg for r in anyp.rows])
    recall_any = {f"{d:g}m,{a:g}deg": float(np.mean((pos_a <= d) & (rot_a <= a))) for d, a in THRESHOLDS}
    timings = {
        s: float(np.median([r.timings.get(s, np.nan) for r in results if r.timings]))
        for s in STAGES
        if any(s in r.timings for r in results)
    }
    return {
        "n": len(results),
        "localized": st.count("localized"),
        "rejected": st.count("rejected"),
        "failed": st.count("failed"),
        "localized_wrong": sum(1 for k, s in rows.items() if s == "localized" and not ok[k]),
        "rejected_wrong": sum(1 for k, s in rows.items() if s == "rejected" and not ok[k]),
        "rejected_correct": sum(1 for k, s in rows.items() if s == "rejected" and ok[k]),
        "recall": recall,
        "recall_any_pose": recall_any,
        "median_position_m": rep.overall.median_position_m,
        "median_rotation_deg": rep.overall.median_rotation_deg,
        "median_position_m_localized": rep.overall.median_position_m_localized,
        "median_rotation_deg_localized": rep.overall.median_rotation_deg_localized,
        "timings_median_s": timings,
        "reasons": sorted({r.reason for r in results if r.reason and r.status != "localized"})[:5],
    }


def fmt_row(split: str, preset: str, s: dict) -> str:
    r = " / ".join(f"{100 * v:.0f}" for v in s["recall"].values())
    med = s["median_position_m"]
    med_s = "inf" if not np.isfinite(med) else f"{100 * med:.1f} cm {s['median_rotation_deg']:.2f} deg"
    return (
        f"| {split} | {preset} | {s['n_db']} | {s['nearest_db_m']:.2f} | {r} | {med_s} | "
        f"{s['localized']} ({s['localized_wrong']} wrong) | {s['rejected']} ({s['rejected_wrong']} wrong) | "
        f"{s['failed']} | {s['timings_median_s'].get('total', float('nan')):.1f} |"
    )


HEADER = (
    "| split | preset | db | nearest db (m, median) | recall 5cm5° / .25m10° / .5m10° / 1m10° (%) | median "
    "(failures = inf) | localized (wrong) | rejected (wrong) | failed | s/query |\n"
    "|---|---|---|---|---|---|---|---|---|---|"
)


def main() -> None:
    p = parser(__doc__)
    add_data(p, required=True)
    p.add_argument("--splits", default=SPLITS)
    add_presets(p)
    p.add_argument("--db-frames", default=DB_FRAMES, help="database stretch START:STOP")
    p.add_argument("--query-frames", default=QUERY_FRAMES, help="query frames START:STOP:STEP")
    add_max_queries(p)
    p.add_argument("--wide-step", type=int, default=WIDE_STEP, help="wide splits: every n-th database frame first")
    p.add_argument("--correct", default="0.5,10", help="'metres,degrees' a returned pose must be within")
    p.add_argument("--baselines", default="", help="also run these inloc.baselines.ablation rows (comma list)")
    add_work(p, "/tmp/inloc_real_frames")
    add_json(p)
    add_set(
        p,
        help="config override on every preset (repeatable; VALUE parsed as JSON, else a string), "
        "e.g. pnp.input=homography_inliers; query-time keys reuse the cached databases",
    )
    a = p.parse_args()
    overrides = parse_sets(a.set)
    tag = "".join(f"_{k}={v}" for k, v in overrides.items()).replace("/", "-")  # logs of other settings apart
    correct = tuple(float(v) for v in a.correct.split(","))

    qds = read_frames(a.data, a.query_frames, as_queries=True)
    queries = spread(qds.queries, a.max_queries)
    qc = np.array([q.pose.center for q in queries])
    print(f"{len(queries)} queries ({a.query_frames}); database stretch {a.db_frames}; correct = {correct}")
    work = Path(a.work)
    out, lines = {}, []
    print(HEADER, flush=True)
    for split in a.splits.split(","):
        src, desc = split_source(split, a.data, a.db_frames, qc, a.wide_step)
        dataset = src if isinstance(src, Dataset) else None
        for preset in a.presets.split(","):
            cfg = get_config(preset).replace(**overrides)
            db_dir = work / f"{split}_{preset}"
            build_s = ensure_database(src, cfg, db_dir)
            built_now = build_s is not None
            loc = Localizer(db_dir, cfg, dataset=dataset)
            t = time.perf_counter()
            res = loc.localize_batch(queries, db_dir / f"results_{len(queries)}q{tag}.txt", progress=False)
            s = summarize(res, queries, correct)
            s.update(
                split=split,
                preset=preset,
                database=desc,
                n_db=len(loc.db),
                nearest_db_m=nearest_db_distance(loc, qc),
                build_s=build_s if built_now else None,
                build_s_per_image=build_s / len(loc.db) if built_now else None,
                run_wall_s=time.perf_counter() - t,
            )
            out[f"{split}/{preset}"] = s
            lines.append(fmt_row(split, preset, s))
            print(lines[-1], flush=True)
            print(
                f"   db: {desc}; stage medians (s): "
                + ", ".join(f"{k} {v:.2f}" for k, v in s["timings_median_s"].items())
                + (f"; build {s['build_s_per_image']:.2f} s/image" if built_now else "")
                + f"; any-pose recall {[round(100 * v) for v in s['recall_any_pose'].values()]}",
                flush=True,
            )
            if a.baselines:
                from inloc.baselines.ablation import run_ablation

                ab = run_ablation(
                    db_dir,
                    queries,
                    {q.name: q.pose for q in queries},
                    out_dir=db_dir / "ablation",
                    config=cfg,
                    rows=a.baselines.split(","),
                    dataset=dataset,
                    progress=False,
                )
                print(ab.table, flush=True)
                out[f"{split}/{preset}"]["baselines"] = ab.table
    print("\n" + HEADER + "\n" + "\n".join(lines))
    print(
        f"(recall over all {len(queries)} queries; rejected/failed count as misses; wrong = outside "
        f"{correct[0]} m / {correct[1]} deg)"
    )
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
