"""DensePE benchmarks: speed / memory, and pose accuracy of DensePE alone on real frames.

  python benchmarks/stage_densepe.py timing  KITCHEN_DIR [--pairs 100 --pnps 10]
  python benchmarks/stage_densepe.py kitchen KITCHEN_DIR [--settings 16/8,16/8+parabola,...] [--out runs/x.json]
  python benchmarks/stage_densepe.py rerank  KITCHEN_DIR [--every 3]
  python benchmarks/stage_densepe.py layout  INLOC_LAYOUT_DIR [--settings ...] [--max-queries 40]

``timing``: one query against ``--pairs`` database frames (640x480, grids precomputed as at build time):
coarse-to-fine matching + homography verification per pair, then ``--pnps`` PnPs; float vs binary;
bytes of one database image's grids.
``kitchen`` (wide baseline split): database = frames 600-999 every 2nd, keeping only frames whose camera
centre is >= 0.75 m from every query; queries = frames 300-449 every 5th. For each query the 10 database
frames with the most GT co-visibility (share of the query's registered depth points that project inside
the database frame; no occlusion test) get one PnP each; the pose with most inliers is kept. Recall =
share of queries with position error within 0.10 / 0.25 m (rotation is reported as the median).
``layout``: DensePE alone on an InLoc layout with reference poses (the synthetic demo building): oracle
shortlist = the 10 same-floor cutouts covering most of the query (GT), one PnP each, best by inliers.
``rerank``: the same split, every database frame matched and verified, top 10 by homography inliers
vs the top 10 by GT co-visibility (share of good views, pose recall with one PnP per candidate).
Timings on a shared 2-core CPU are noisy: medians are printed.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from common import get_config, parser, read_frames, wide_database
from inloc.features.grids import extract_grids
from inloc.geometry import pose_error
from inloc.matching import match_coarse_to_fine, rerank, verify
from inloc.pose import estimate_pose

G168 = {"coarse_bin": 16, "coarse_stride": 16, "fine_bin": 8, "fine_stride": 8}
SETTINGS = {  # parabola2 and fine_subsample rows: options removed in issue 25 (RESULTS.md)
    # name: (dense overrides, matching overrides, pnp overrides)
    "16/8": (dict(G168), {"refine": "none"}, {}),
    "16/8+parabola": (dict(G168), {"refine": "parabola"}, {}),
    "16/8+parabola+bilinear": (dict(G168), {"refine": "parabola"}, {"xyz_interpolation": "bilinear"}),
    "16/8+parabola binary": (dict(G168, binarize=True), {"refine": "parabola"}, {}),
    "16/8 binary": (dict(G168, binarize=True), {"refine": "none"}, {}),
    "24x16/6x4": ({"coarse_bin": 24, "coarse_stride": 16, "fine_bin": 6, "fine_stride": 4}, {"refine": "none"}, {}),
    "24x16/6x4+parabola": (
        {"coarse_bin": 24, "coarse_stride": 16, "fine_bin": 6, "fine_stride": 4},
        {"refine": "parabola"},
        {},
    ),
}


def make_config(name: str):
    cfg = get_config()
    dense, match, pnp = SETTINGS[name]
    for sec, kv in (("dense", dense), ("matching", match), ("pnp", pnp)):
        for k, v in kv.items():
            setattr(getattr(cfg, sec), k, v)
    return cfg


def kitchen(root: str, frames: range):
    """Frames as database images (pose, depth): the queries' depth gives their GT co-visibility."""
    return read_frames(root, frames).database


def wide_split(root: str, min_dist: float) -> list:
    """The wide split's database (common.py): frames 600-999 every 2nd, >= ``min_dist`` m from every query."""
    qc = np.stack([q.pose.center for q in kitchen(root, range(300, 450, 5))])
    return wide_database(root, qc, min_dist)


# ------------------------------------------------------------------------------------------ timing
def cmd_timing(a) -> None:
    db = kitchen(a.root, range(600, 1000, max(1, 400 // a.pairs)))[: a.pairs]
    q = kitchen(a.root, range(300, 301))[0]
    q_rgb = q.load_image()
    xyz = [d.load_xyz() for d in db[: a.pnps]]
    rgbs = [d.load_image() for d in db]
    for binary in (False, True):
        cfg = make_config(a.setting)
        cfg.dense.binarize = binary
        grids = [extract_grids(r, cfg.dense) for r in rgbs]
        t_ext, t_pair, t_pnp, tq, cpu = [], [], [], [], []
        for _ in range(a.repeats):
            c0 = time.process_time()
            t0 = time.perf_counter()
            gq = extract_grids(q_rgb, cfg.dense)
            t1 = time.perf_counter()
            ms = []
            for g in grids:
                s = time.perf_counter()
                m = match_coarse_to_fine(gq, g, cfg.matching)
                verify(m, gq.image_size, g.image_size, len(g.fine), cfg.homography)
                t_pair.append(time.perf_counter() - s)
                ms.append(m)
            for m, X in zip(ms[: a.pnps], xyz):
                s = time.perf_counter()
                estimate_pose(m.q_xy, m.db_xy, X, q.camera, cfg.pnp)
                t_pnp.append(time.perf_counter() - s)
            t_ext.append(t1 - t0)
            tq.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        g = grids[0]
        print(
            f"{'binary' if binary else 'float '}: query grids {np.median(t_ext) * 1e3:.0f} ms, "
            f"pair (match+H) {np.median(t_pair) * 1e3:.1f} ms, PnP {np.median(t_pnp) * 1e3:.1f} ms, "
            f"query ({len(grids)} pairs -> {a.pnps} PnPs) {np.median(tq):.2f} s wall, {np.median(cpu):.2f} s CPU; "
            f"grids of one db image "
            f"{g.nbytes() / 1e6:.2f} MB (descriptors {(g.coarse.nbytes + g.fine.nbytes) / 1e6:.3f} MB; "
            f"{len(g.coarse)} coarse + {len(g.fine)} fine cells)"
        )


# ------------------------------------------------------------------------------------------ kitchen
def covisibility(q_xyz: np.ndarray, db) -> np.ndarray:
    X = q_xyz[::4, ::4].reshape(-1, 3)
    X = X[np.isfinite(X).all(1)]
    out = np.zeros(len(db))
    for i, d in enumerate(db):
        uv, z = d.camera.project(d.pose.transform(X))
        out[i] = np.mean(
            (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < d.camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < d.camera.height)
        )
    return out


def cmd_kitchen(a) -> None:
    queries = kitchen(a.root, range(300, 450, 5))
    ds_all, db = wide_split(a.root, a.min_dist)
    print(
        f"{len(queries)} queries, {len(db)}/{len(ds_all.database)} database frames >= {a.min_dist} m from every query"
    )
    shortlist = {}
    for q in queries:
        cov = covisibility(q.load_xyz(), db)
        shortlist[q.name] = [int(i) for i in np.argsort(-cov)[: a.top] if cov[i] > 0]
    used = sorted({i for v in shortlist.values() for i in v})
    xyz = {i: db[i].load_xyz() for i in used}
    rgb_db = {i: db[i].load_image() for i in used}
    rgb_q = {q.name: q.load_image() for q in queries}
    results = {}
    for name in a.settings.split(","):
        cfg = make_config(name)
        gdb = {i: extract_grids(rgb_db[i], cfg.dense) for i in used}
        errs, times, n_inl, ratios = [], [], [], []
        for q in queries:
            t0 = time.perf_counter()
            gq = extract_grids(rgb_q[q.name], cfg.dense)
            best = None
            for i in shortlist[q.name]:
                m = match_coarse_to_fine(gq, gdb[i], cfg.matching)
                e = estimate_pose(m.q_xy, m.db_xy, xyz[i], q.camera, cfg.pnp)
                if e.ok and (best is None or e.n_inliers > best.n_inliers):
                    best = e
            times.append(time.perf_counter() - t0)
            if best is None:
                errs.append((np.inf, np.inf))
                continue
            errs.append(pose_error(q.pose, best.pose))
            n_inl.append(best.n_inliers)
            ratios.append(best.inlier_ratio)
        E = np.array(errs)
        r = {
            "recall_0.10": float(np.mean(E[:, 0] <= 0.10)),
            "recall_0.25": float(np.mean(E[:, 0] <= 0.25)),
            "median_pos_m": float(np.median(E[:, 0])),
            "median_rot_deg": float(np.median(E[:, 1])),
            "median_s_per_query": float(np.median(times)),
            "median_inliers": float(np.median(n_inl or [0])),
            "errors": E.tolist(),
        }
        results[name] = r
        print(
            f"{name:28s} <=0.10 m {100 * r['recall_0.10']:5.1f} %  <=0.25 m {100 * r['recall_0.25']:5.1f} %  "
            f"median {100 * r['median_pos_m']:.1f} cm / {r['median_rot_deg']:.2f} deg  "
            f"{r['median_s_per_query']:.2f} s/query ({len(shortlist[queries[0].name])} PnPs)",
            flush=True,
        )
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(results, indent=1))


def cmd_rerank(a) -> None:
    """Homography re-ranking: all wide-split database frames -> top 10 by inliers, vs the GT top 10."""
    queries = kitchen(a.root, range(300, 450, 5 * a.every))
    _, db = wide_split(a.root, a.min_dist)
    cfg = make_config("16/8")  # (the setting the measurement below was made with)
    gdb = [extract_grids(d.load_image(), cfg.dense) for d in db]
    xyz: dict[int, np.ndarray] = {}
    rows = []
    for q in queries:
        cov = covisibility(q.load_xyz(), db)
        gq = extract_grids(q.load_image(), cfg.dense)
        ms, inl = [], []
        for g in gdb:
            m = match_coarse_to_fine(gq, g, cfg.matching)
            inl.append(verify(m, gq.image_size, g.image_size, len(g.fine), cfg.homography).n_inliers)
            ms.append(m)
        top_h = rerank(np.zeros(len(db)), np.array(inl), cfg.homography)
        top_gt = np.argsort(-cov)[: cfg.homography.rerank_top]
        res = {}
        for name, top in (("H", top_h), ("GT", top_gt)):
            best = None
            for i in top:
                if i not in xyz:
                    xyz[i] = db[i].load_xyz()
                e = estimate_pose(ms[i].q_xy, ms[i].db_xy, xyz[i], q.camera, cfg.pnp)
                if e.ok and (best is None or e.n_inliers > best.n_inliers):
                    best = e
            res[name] = pose_error(q.pose, best.pose)[0] if best else np.inf
        rows.append(
            (cov[top_h].mean(), cov[top_gt].mean(), np.mean(cov > 0.3), np.mean(cov[top_h] > 0.3), res["H"], res["GT"])
        )
        print(q.name, " ".join(f"{v:.3f}" for v in rows[-1]), flush=True)
    R = np.array(rows)
    print(
        f"{len(rows)} queries x {len(db)} database frames: mean GT co-visibility of the top 10 by homography "
        f"inliers {R[:, 0].mean():.3f} vs GT top 10 {R[:, 1].mean():.3f}; share with co-visibility > 0.3: "
        f"top-10 H {R[:, 3].mean():.2f} vs all frames {R[:, 2].mean():.2f}; pose recall <=0.25 m with the H "
        f"top 10 {np.mean(R[:, 4] <= 0.25):.2f} vs GT top 10 {np.mean(R[:, 5] <= 0.25):.2f} "
        f"(<=0.10 m {np.mean(R[:, 4] <= 0.10):.2f} vs {np.mean(R[:, 5] <= 0.10):.2f})"
    )


def cmd_layout(a) -> None:
    """DensePE alone on an InLoc layout with reference poses (e.g. the synthetic demo building)."""
    from inloc.datasets.inloc_layout import read_inloc_layout
    from inloc.geometry import project_points

    ds = read_inloc_layout(a.root)
    queries = [q for q in ds.queries if q.pose is not None][: a.max_queries]
    for name in a.settings.split(","):
        cfg = make_config(name)
        errs, times = [], []
        for q in queries:
            # oracle shortlist: same floor, within 4 m, facing alike, ranked by GT coverage of the query
            near = [
                d
                for d in ds.database
                if d.floor == q.floor
                and d.pose.R[2] @ q.pose.R[2] > 0.3
                and np.linalg.norm(d.pose.center - q.pose.center) < 4.0
            ]
            cov, xyzs = [], []
            for d in near:
                X = d.load_xyz()
                P = X[::8, ::8].reshape(-1, 3)
                P = P[np.isfinite(P).all(1)]
                uv, z = project_points(q.pose, q.camera, P)
                ok = (
                    (z > 0)
                    & (uv[:, 0] >= 0)
                    & (uv[:, 0] < q.camera.width)
                    & (uv[:, 1] >= 0)
                    & (uv[:, 1] < q.camera.height)
                )
                cov.append(len(np.unique((uv[ok, 1] // 32) * 10_000 + uv[ok, 0] // 32)))
                xyzs.append(X)
            top = np.argsort(-np.array(cov))[: a.top]
            t0 = time.perf_counter()
            gq = extract_grids(q.load_image(), cfg.dense)
            best = None
            for i in top:
                g = extract_grids(near[i].load_image(), cfg.dense)  # (stored at build time in the pipeline)
                m = match_coarse_to_fine(gq, g, cfg.matching)
                e = estimate_pose(m.q_xy, m.db_xy, xyzs[i], q.camera, cfg.pnp)
                if e.ok and (best is None or e.n_inliers > best.n_inliers):
                    best = e
            times.append(time.perf_counter() - t0)
            errs.append(pose_error(q.pose, best.pose) if best else (np.inf, np.inf))
        E = np.array(errs)
        print(
            f"{name:24s} {len(E)} queries: within 0.10 / 0.25 / 0.5 m (and 10 deg) "
            + " / ".join(f"{100 * np.mean((E[:, 0] <= t) & (E[:, 1] <= 10)):.1f} %" for t in (0.10, 0.25, 0.5))
            + f"; median {100 * np.median(E[:, 0]):.1f} cm / {np.median(E[:, 1]):.2f} deg; "
            f"{np.median(times):.2f} s/query wall incl. db grids",
            flush=True,
        )


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--threads", type=int, default=2)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("timing")
    t.add_argument("root")
    t.add_argument("--pairs", type=int, default=100)
    t.add_argument("--pnps", type=int, default=10)
    t.add_argument("--repeats", type=int, default=3)
    t.add_argument("--setting", default="16/8", choices=sorted(SETTINGS))
    k = sub.add_parser("kitchen")
    k.add_argument("root")
    k.add_argument("--settings", default=",".join(SETTINGS))
    k.add_argument("--min-dist", type=float, default=0.75)
    k.add_argument("--top", type=int, default=10)
    k.add_argument("--out")
    r = sub.add_parser("rerank")
    r.add_argument("root")
    r.add_argument("--every", type=int, default=3, help="use every n-th query")
    r.add_argument("--min-dist", type=float, default=0.75)
    lay = sub.add_parser("layout")
    lay.add_argument("root")
    lay.add_argument("--settings", default="16/8,16/8+parabola,24x16/6x4")
    lay.add_argument("--top", type=int, default=10)
    lay.add_argument("--max-queries", type=int, default=40)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    import faiss

    faiss.omp_set_num_threads(a.threads)  # else faiss' OpenMP pool spins against torch's on a busy box
    {"timing": cmd_timing, "kitchen": cmd_kitchen, "rerank": cmd_rerank, "layout": cmd_layout}[a.cmd](a)


if __name__ == "__main__":
    main()
