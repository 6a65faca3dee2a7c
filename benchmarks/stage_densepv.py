"""DensePV benchmarks: timing, DensePE alone vs DensePE + DensePV, acceptance trade-off.

  python benchmarks/stage_densepv.py timing  KITCHEN_DIR [--repeats 5]
  python benchmarks/stage_densepv.py kitchen KITCHEN_DIR --split near|wide --out runs/kitchen_near.json
  python benchmarks/stage_densepv.py layout  INLOC_LAYOUT_DIR --out runs/demo.json [--top-k 30]
  python benchmarks/stage_densepv.py rescore KITCHEN_DIR|LAYOUT_DIR runs/kitchen_near.json --out runs/x.json \
      [--set pv.splat=2 ...]        (DensePV again on the stored candidate poses, other PV settings)
  python benchmarks/stage_densepv.py analyse runs/*.json

``kitchen``/``layout`` run a self-contained DensePE (dense RootSIFT grids -> coarse-to-fine matches ->
homography re-ranking -> one P3P-LO-RANSAC per top-10 candidate; shortlist: all database images for the
small kitchen database, DenseVLAD top-k for a layout) then DensePV on every candidate pose, and store
every candidate's evidence (pose, inliers, ratio, PV score) with the reference pose. ``analyse`` replays
the selection (inliers = DensePE alone, PV score = DensePE + DensePV) and acceptance rules on them.
Timings on a shared 2-core CPU are noisy: medians are printed.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import cv2
import numpy as np

from common import Config, apply_sets, get_config, parser, read_frames
from inloc.config import AcceptanceConfig
from inloc.datasets.model import DatabaseImage, Dataset, Query
from inloc.geometry import Camera, Pose, pose_error
from inloc.verify import CandidateEvidence, decide, verify_candidates
from inloc.verify.points import CandidatePoints
from inloc.verify.render import render_camera, render_points

KITCHEN_FRAMES = range(300, 1000)


# ------------------------------------------------------------------------------------------ data
def kitchen_dataset(root: str) -> Dataset:
    return read_frames(root, KITCHEN_FRAMES)


def kitchen_split(ds: Dataset, split: str, min_dist: float = 0.75) -> tuple[list[DatabaseImage], list[Query]]:
    """near: temporal split (db 300-649 every 10th, queries 650-999 every 10th, 0.03-0.48 m apart);
    wide: queries 700-795 every 5th, database = frames >= ``min_dist`` from EVERY query, every 8th."""
    num = lambda d: int(d.scan.split("-")[1])  # noqa: E731  frame-000123
    by_n = {num(d): d for d in ds.database}
    if split == "near":
        db = [by_n[n] for n in range(300, 650, 10)]
        qs = [by_n[n] for n in range(650, 1000, 10)]
    elif split == "wide":
        qs = [by_n[n] for n in range(700, 800, 5)]
        qc = np.array([q.pose.center for q in qs])
        far = [d for n, d in sorted(by_n.items()) if np.linalg.norm(qc - d.pose.center, axis=1).min() >= min_dist]
        db = far[::8]
    else:
        raise SystemExit(f"unknown split {split!r}")
    return db, [Query(d.name, d.image_path, d.camera, d.pose, d.floor) for d in qs]


# ------------------------------------------------------------------------------------ pipeline
class MiniPE:
    """DensePE over a fixed database list (grids cached in memory)."""

    def __init__(self, db: list[DatabaseImage], cfg: Config):
        from inloc.features.grids import extract_grids

        self.db, self.cfg = db, cfg
        t = time.perf_counter()
        self.grids = [extract_grids(d.load_image(), cfg.dense) for d in db]
        print(f"  database grids: {len(db)} images in {time.perf_counter() - t:.1f} s")

    def candidates(self, rgb: np.ndarray, cam: Camera, shortlist: list[int] | None = None) -> tuple[list, dict]:
        from inloc.features.grids import extract_grids
        from inloc.matching.coarse_to_fine import match_coarse_to_fine
        from inloc.matching.homography import rerank, verify
        from inloc.pose.pnp import estimate_pose

        cfg, T = self.cfg, {}
        t = time.perf_counter()
        qg = extract_grids(rgb, cfg.dense)
        idx = list(range(len(self.db))) if shortlist is None else list(shortlist)
        ms, nh = [], []
        for i in idx:
            m = match_coarse_to_fine(qg, self.grids[i], cfg.matching)
            h = verify(m, qg.image_size, self.grids[i].image_size, len(self.grids[i].fine), cfg.homography)
            ms.append(m)
            nh.append(h.n_inliers)
        order = rerank(np.zeros(len(idx)), np.array(nh), cfg.homography)
        T["match"] = time.perf_counter() - t
        t = time.perf_counter()
        out = []
        for k in order:
            d = self.db[idx[k]]
            est = estimate_pose(ms[k].q_xy, ms[k].db_xy, d.load_xyz(), cam, cfg.pnp)
            out.append(
                {
                    "db": d.name,
                    "db_index": int(idx[k]),
                    "n_h": int(nh[k]),
                    "pose": est.pose,
                    "n_inliers": int(est.n_inliers),
                    "ratio": float(est.inlier_ratio),
                }
            )
        T["pnp"] = time.perf_counter() - t
        return out, T


def run(
    ds: Dataset,
    db: list[DatabaseImage],
    queries: list[Query],
    cfg: Config,
    out: Path,
    shortlists: dict[str, list[int]] | None = None,
    split: str | None = None,
) -> None:
    pe = MiniPE(db, cfg)
    by_name = {d.name: d for d in db}
    cache = _candidate_points(ds, db, cfg)
    recs = []
    for qi, q in enumerate(queries):
        rgb = q.load_image()
        cands, T = pe.candidates(rgb, q.camera, None if shortlists is None else shortlists[q.name])
        poses = [c["pose"] for c in cands]
        for src in ("scan", "nearby"):
            t = time.perf_counter()
            pts = _points_fn(src, by_name, cands, poses, cache)
            res = verify_candidates(rgb, q.camera, poses, pts, cfg.pv)
            T[f"pv_{src}"] = time.perf_counter() - t
            for c, r in zip(cands, res):
                c[f"pv_{src}"] = float(r.score)
        for c in cands:
            p = c.pop("pose")
            c["pose"] = None if p is None else [*p.quaternion.tolist(), *p.t.tolist()]
            c["err"] = None if p is None else list(pose_error(q.pose, p))
        recs.append({"query": q.name, "floor": q.floor, "candidates": cands, "timings": T})
        best = max(cands, key=lambda c: c["pv_scan"]) if cands else None
        print(
            f"  [{qi + 1}/{len(queries)}] {q.name}: PV best err {best and best['err']} "
            f"t={ {k: round(v, 2) for k, v in T.items()} }",
            flush=True,
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {"config": cfg.name, "split": split, "pv": cfg.to_dict()["pv"], "records": recs},
            indent=1,
            default=lambda o: o.item() if hasattr(o, "item") else str(o),
        )
    )
    print(f"wrote {out}")


def _candidate_points(ds: Dataset, db: list[DatabaseImage], cfg: Config) -> CandidatePoints:
    """The localizer's own point selection ("nearby"), with every scan of this small database cached."""
    pv = dataclasses.replace(cfg.pv, point_source="nearby", cache_scans=max(cfg.pv.cache_scans, len(ds.scans)))
    return CandidatePoints(ds.scans, db, pv)


def _points_fn(src: str, by_name, cands, poses, points: CandidatePoints):
    """Per-candidate point source for verify_candidates: the candidate's own scan, or nearby scans fused."""
    if src == "scan":
        return lambda i: points.cache.get(by_name[cands[i]["db"]].scan)
    return lambda i: points(by_name[cands[i]["db"]], poses[i])


def rescore(ds: Dataset, db: list[DatabaseImage], queries: list[Query], cfg: Config, src_json: Path, out: Path) -> None:
    """DensePV again on the candidate poses stored by ``run`` (other PV settings, same DensePE)."""
    data = json.loads(src_json.read_text())
    by_name, qby = {d.name: d for d in db}, {q.name: q for q in queries}
    cache = _candidate_points(ds, db, cfg)
    for k, rec in enumerate(data["records"]):
        q = qby[rec["query"]]
        cands = rec["candidates"]
        poses = [_pose(c["pose"]) for c in cands]
        rgb = q.load_image()
        for src in ("scan", "nearby"):
            t = time.perf_counter()
            pts = _points_fn(src, by_name, cands, poses, cache)
            for c, r in zip(cands, verify_candidates(rgb, q.camera, poses, pts, cfg.pv)):
                c[f"pv_{src}"] = float(r.score)
            rec["timings"][f"pv_{src}"] = time.perf_counter() - t
        print(f"  [{k + 1}/{len(data['records'])}] {q.name} rescored", flush=True)
    data["pv"] = cfg.to_dict()["pv"]
    out.write_text(json.dumps(data, indent=1))
    print(f"wrote {out}")


# --------------------------------------------------------------------------------------- analyse
def _pose(v) -> Pose | None:
    return None if v is None else Pose.from_qt(np.array(v[:4]), np.array(v[4:]))


def recall(errs: list, thr=(0.25, 0.5, 1.0), deg=10.0) -> dict:
    e = np.array([x if x is not None else (np.inf, np.inf) for x in errs], float).reshape(-1, 2)
    r = {f"{t}m": 100 * float(np.mean((e[:, 0] <= t) & (e[:, 1] <= deg))) for t in thr}
    fin = e[np.isfinite(e[:, 0])]
    r["med_m"] = float(np.median(e[:, 0])) if len(e) else float("nan")
    r["med_deg"] = float(np.median(e[:, 1])) if len(e) else float("nan")
    r["n"] = len(e)
    r["n_pose"] = len(fin)
    return r


def evidence(rec: dict, src: str) -> list[CandidateEvidence]:
    return [
        CandidateEvidence(_pose(c["pose"]), c["n_inliers"], c["ratio"], c[f"pv_{src}"], 0.0, c["db"])
        for c in rec["candidates"]
    ]


def analyse(paths: list[str], correct=(0.5, 10.0)) -> None:
    def R(**kw) -> AcceptanceConfig:  # explicit rules: only what is named is on
        return AcceptanceConfig(**{"min_agreeing": 1, "min_pv_margin": 1.0, **kw})

    rules = {
        "argmax (paper)": R(enabled=False),
        "inliers>=15": R(min_inliers=15),
        "inl>=15 ratio>=0.08": R(min_inliers=15, min_inlier_ratio=0.08),
        "inl>=15 ratio>=0.25": R(min_inliers=15, min_inlier_ratio=0.25),
        "agree>=2": R(min_inliers=15, min_agreeing=2),
        "agree>=3": R(min_inliers=15, min_agreeing=3),
        "agree>=2|ratio>=0.25": R(min_inliers=15, min_agreeing=2, strong_inlier_ratio=0.25),
        "agree>=3|ratio>=0.25": R(min_inliers=15, min_agreeing=3, strong_inlier_ratio=0.25),
        "agree>=2 margin>=1.1": R(min_inliers=15, min_agreeing=2, min_pv_margin=1.1),
        "agree>=2 margin>=1.2": R(min_inliers=15, min_agreeing=2, min_pv_margin=1.2),
        "margin>=1.2": R(min_inliers=15, min_pv_margin=1.2),
        "default": get_config().acceptance,
    }
    for p in paths:
        data = json.loads(Path(p).read_text())
        recs = data["records"]
        print(f"\n== {p} ({len(recs)} queries)")
        pe = []
        for r in recs:
            ok = [c for c in r["candidates"] if c["pose"] is not None]
            pe.append(max(ok, key=lambda c: c["n_inliers"])["err"] if ok else None)
        print(f"  DensePE alone (most inliers):  {_fmt(recall(pe))}")
        for src in ("scan", "nearby"):
            pv = []
            for r in recs:
                ok = [c for c in r["candidates"] if c["pose"] is not None]
                pv.append(max(ok, key=lambda c: c[f"pv_{src}"])["err"] if ok else None)
            print(f"  DensePE + DensePV ({src:6s}):    {_fmt(recall(pv))}")
        oracle = [min((c["err"] for c in r["candidates"] if c["err"]), key=lambda e: e[0], default=None) for r in recs]
        print(f"  oracle (best of top-10):       {_fmt(recall(oracle))}")
        for src in ("nearby", "scan"):
            print(
                f"  acceptance (PV {src}; correct = {correct[0]} m & {correct[1]} deg). As run: kept correct / "
                "correct, rejected wrong / wrong. 'Unmapped': the query's correct candidates removed (its place "
                "is not in the map), every answer is wrong: rejected / queries"
            )
            for name, rule in rules.items():
                (kc, c_all, rw, w_all), (ru, n_u) = acceptance_counts(recs, rule, src, correct)
                print(
                    f"    {name:26s} kept {kc:3d}/{c_all:<3d} rejected {rw:3d}/{w_all:<3d}  unmapped: rejected "
                    f"{ru:3d}/{n_u}"
                )
        tim = {k: float(np.median([r["timings"][k] for r in recs])) for k in recs[0]["timings"]}
        print("  median timings (s): " + ", ".join(f"{k} {v:.2f}" for k, v in tim.items()))


def _good(e, correct) -> bool:
    return e is not None and e[0] <= correct[0] and e[1] <= correct[1]


def acceptance_counts(recs: list, rule: AcceptanceConfig, src: str, correct) -> tuple:
    """((kept correct, correct, rejected wrong, wrong), (rejected, n)) as run and with the place unmapped."""
    kc = c_all = rw = w_all = ru = n_u = 0
    for r in recs:
        d = decide(evidence(r, src), rule)
        good = d.best_index is not None and _good(r["candidates"][d.best_index]["err"], correct)
        c_all += good
        w_all += not good
        kc += good and d.accepted
        rw += (not good) and (not d.accepted)
        bad = [c for c in r["candidates"] if c["pose"] is not None and not _good(c["err"], correct)]
        if bad:
            n_u += 1
            ru += not decide(evidence({"candidates": bad}, src), rule).accepted
    return (kc, c_all, rw, w_all), (ru, n_u)


def _fmt(r: dict) -> str:
    return (
        f"{r['0.25m']:5.1f} / {r['0.5m']:5.1f} / {r['1.0m']:5.1f} %  median {100 * r['med_m']:.1f} cm "
        f"{r['med_deg']:.2f} deg  ({r['n_pose']}/{r['n']} with a pose)"
    )


# ---------------------------------------------------------------------------------------- timing
def timing(root: str, repeats: int) -> None:
    ds = kitchen_dataset(root)
    cfg = get_config().pv
    db = {d.name: d for d in ds.database}
    q = db["frame-000700.color.jpg"]
    pts = [ds.scans[f"frame-{n:06d}"].load() for n in range(690, 730, 5)]  # 8 frames fused ("nearby")
    xyz, rgb = np.concatenate([p[0] for p in pts]), np.concatenate([p[1] for p in pts])
    img = q.load_image()
    big_cam = q.camera.scaled(4032, 3024)
    big = cv2.resize(img, (4032, 3024), interpolation=cv2.INTER_CUBIC)
    print(f"points rendered per candidate: {len(xyz)} (8 fused RGB-D frames)")

    def clock(f) -> tuple[float, float]:
        w, c = time.perf_counter(), time.process_time()
        f()
        return time.perf_counter() - w, time.process_time() - c

    for name, im, cam in (("640x480", img, q.camera), ("4032x3024", big, big_cam)):
        rc = render_camera(cam, cfg)
        poses = [q.pose] * 10
        rows = {"render": [], "1 candidate": [], "query, 10 candidates": []}
        for _ in range(repeats):
            rows["render"].append(clock(lambda: render_points(xyz, rgb, q.pose, rc)))
            rows["1 candidate"].append(clock(lambda: verify_candidates(im, cam, poses[:1], [(xyz, rgb)], cfg)))
            rows["query, 10 candidates"].append(
                clock(lambda: verify_candidates(im, cam, poses, [(xyz, rgb)] * 10, cfg))
            )
        print(f"query {name} -> render {rc.width}x{rc.height} (median of {repeats}; wall s / CPU s):")
        for k, v in rows.items():
            a = np.array(v)
            print(f"    {k:30s} {np.median(a[:, 0]):7.3f} / {np.median(a[:, 1]):7.3f}")


# ------------------------------------------------------------------------------------------ main
def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("mode", choices=["timing", "kitchen", "layout", "analyse", "rescore"])
    ap.add_argument("paths", nargs="+")
    ap.add_argument("--split", default="near", choices=["near", "wide"])
    ap.add_argument("--out", default="runs/densepv.json")
    ap.add_argument("--config", default="default")
    ap.add_argument("--top-k", type=int, default=30, help="layout: DenseVLAD shortlist size")
    ap.add_argument("--max-queries", type=int, default=None)
    ap.add_argument("--store", default=None, help="layout: reuse the DenseVLAD of this built database")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="config overrides key=value (JSON value), several after one --set",
    )
    a = ap.parse_args()
    cfg = apply_sets(get_config(a.config), a.set)
    if a.mode == "timing":
        timing(a.paths[0], a.repeats)
    elif a.mode == "analyse":
        analyse(a.paths)
    elif a.mode == "rescore":
        root, src = a.paths
        if Path(root, "database").is_dir():
            from inloc.datasets.inloc_layout import read_inloc_layout

            ds = read_inloc_layout(root)
            db, qs = ds.database, ds.queries
        else:
            ds = kitchen_dataset(root)
            split = json.loads(Path(src).read_text()).get("split") or a.split
            db, qs = kitchen_split(ds, split)
        rescore(ds, db, qs, cfg, Path(src), Path(a.out))
    elif a.mode == "kitchen":
        ds = kitchen_dataset(a.paths[0])
        db, qs = kitchen_split(ds, a.split)
        qs = qs[: a.max_queries]
        print(
            f"kitchen {a.split}: {len(db)} database frames, {len(qs)} queries; nearest database camera "
            f"{np.median([min(np.linalg.norm(q.pose.center - d.pose.center) for d in db) for q in qs]):.2f} m "
            "(median)"
        )
        run(ds, db, qs, cfg, Path(a.out), split=a.split)
    else:
        from inloc.datasets.inloc_layout import read_inloc_layout
        from inloc.retrieval.densevlad import DenseVLAD

        ds = read_inloc_layout(a.paths[0])
        qs = [q for q in ds.queries if q.pose is not None][: a.max_queries]
        t = time.perf_counter()
        if a.store:  # reuse a built database's DenseVLAD (inloc build): no vocabulary / whitening fit
            import h5py

            names = [r["name"] for r in json.loads(Path(a.store, "names.json").read_text())]
            if names != [d.name for d in ds.database]:
                raise SystemExit(f"{a.store} was built on another database")
            dv = DenseVLAD.load(Path(a.store, "describer.h5"))
            with h5py.File(Path(a.store, "global.h5"), "r") as f:
                G = np.asarray(f["global"])
        else:
            dv = DenseVLAD(cfg.retrieval.densevlad)
            G = dv.fit_describe(d.load_image() for d in ds.database)
        sl = {}
        for q in qs:
            s = G @ dv.describe(q.load_image()).ravel()
            sl[q.name] = [int(i) for i in np.argsort(-s)[: a.top_k]]
        print(f"DenseVLAD shortlists (top {a.top_k}) in {time.perf_counter() - t:.0f} s")
        run(ds, ds.database, qs, cfg, Path(a.out), sl)


if __name__ == "__main__":
    main()
