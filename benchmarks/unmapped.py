"""Unmapped places: does the acceptance rule say "not localized" when the query's place is not in the map?
(issue 17; thresholds held out, issue 16 item 5)

    python benchmarks/unmapped.py run    --work /tmp/unmapped [--cases NAME,...] [--kitchen DIR] [--sun3d DIR]
    python benchmarks/unmapped.py table  --work /tmp/unmapped [--set acceptance.KEY=VALUE ...] [--preset P]
    python benchmarks/unmapped.py sweep  --work /tmp/unmapped --plot benchmarks/figures/unmapped_roc.png

Cases (database x queries; "unmapped" = no query's place is in the database, so EVERY accepted answer is wrong):
  real, report:  kitchen databases from frames 600-999 (``s20`` every 20th = 20 frames, ``s10`` = 40, ``d2`` every
                 2nd = 200, ``w0.75`` = of every 2nd the frames >= 0.75 m from every mapped query = the wide
                 split of benchmarks/real_frames.py) x (mapped) frames 300-449 every 5th (30, real_frames'
                 queries) and x (unmapped) the 50 SUN3D study-room frames (s20; every 2nd frame, 25, for the
                 others: the 50 frames span 0.55 m of camera path, neighbours are near-duplicates); the SUN3D database (50 frames) x the
                 30 kitchen queries (unmapped).
  real, tune:    kitchen frames 300-599 every 6th (50) x (mapped) frames 600-999 every 16th (25), x (unmapped)
                 the SUN3D frames. Thresholds are chosen on these (and synthetic tune) only.
  synthetic:     ``tiny`` (tune) and ``demo`` (report) buildings (seed 0): all queries against the whole
                 database (mapped), and the queries of floor F2 against a database WITHOUT F2's images and
                 scans (unmapped; F1 and the confuser F3 stay).
Databases, JSON-lines logs (every candidate's evidence: ``LocalizationResult.to_json``) and each case's
reference poses are cached in ``--work`` (a rerun resumes). ``table`` / ``sweep`` REPLAY the acceptance decision
from the logs (``CandidateResult.evidence`` -> ``inloc.verify.acceptance.decide``): any threshold costs nothing.
Correct = within 0.5 m / 10 deg of the reference (mapped queries); unmapped answers are wrong by construction.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # real_frames (its database splits)

from inloc.config import Config, get_config  # noqa: E402
from inloc.datasets.model import Dataset  # noqa: E402
from inloc.datasets.source import SourceSpec, load_source  # noqa: E402
from inloc.geometry import Pose, pose_error  # noqa: E402
from inloc.localizer import Localizer, LocalizationResult, build_database, read_log  # noqa: E402
from inloc.store import Store  # noqa: E402
from inloc.verify.acceptance import decide  # noqa: E402

KITCHEN = "/work/shared/data/7scenes-redkitchen"
SUN3D = "/work/shared/data/sun3d-studyroom-a"
RF_QUERIES = "300:450:5"          # benchmarks/real_frames.py's queries (mapped, report)
TUNE_DB, TUNE_QUERIES = "300:600:6", "600:1000:16"
CORRECT = (0.5, 10.0)


@dataclass(frozen=True)
class Case:
    name: str
    db: str            # key of DATABASES
    queries: str       # key of QUERY_SETS
    mapped: bool
    role: str          # "tune" | "report"


DATABASES = ("kitchen_s20", "kitchen_s10", "kitchen_d2", "kitchen_w0.75", "kitchen_tune", "sun3d",
             "tiny", "tiny_noF2", "demo", "demo_noF2")
CASES = [
    Case("tiny/mapped", "tiny", "tiny", True, "tune"),
    Case("tiny/unmapped F2", "tiny_noF2", "tiny_F2", False, "tune"),
    Case("kitchen300-599/mapped", "kitchen_tune", "kitchen_tune", True, "tune"),
    Case("kitchen300-599/SUN3D", "kitchen_tune", "sun3d", False, "tune"),
    Case("kitchen s20/mapped", "kitchen_s20", "kitchen_rf", True, "report"),
    Case("kitchen s20/SUN3D", "kitchen_s20", "sun3d", False, "report"),
    Case("SUN3D/kitchen", "sun3d", "kitchen_rf", False, "report"),
    Case("demo/mapped", "demo", "demo", True, "report"),
    Case("demo/unmapped F2", "demo_noF2", "demo_F2", False, "report"),
    Case("kitchen s10/mapped", "kitchen_s10", "kitchen_rf", True, "report"),
    Case("kitchen s10/SUN3D", "kitchen_s10", "sun3d2", False, "report"),
    Case("kitchen d2/mapped", "kitchen_d2", "kitchen_rf", True, "report"),
    Case("kitchen d2/SUN3D", "kitchen_d2", "sun3d2", False, "report"),
    Case("kitchen w0.75/mapped", "kitchen_w0.75", "kitchen_rf", True, "report"),
    Case("kitchen w0.75/SUN3D", "kitchen_w0.75", "sun3d2", False, "report"),
]


def slug(s: str) -> str:
    return s.replace("/", "__").replace(" ", "_")


# ------------------------------------------------------------------------------------ data
def sun3d_spec(root: str) -> SourceSpec:
    k = str(Path(root).resolve() / "camera-intrinsics.txt")  # one K for colour and registered depth
    return SourceSpec(kind="rgbd", root=str(Path(root).resolve()), color_intrinsics=k, depth_intrinsics=k,
                      registered=True)


def synthetic_building(work: Path, preset: str) -> Path:
    from inloc.datasets.synthetic import generate

    out = work / f"building_{preset}"
    if not (out / "synthetic" / "building.json").is_file():
        generate(preset, seed=0, out=out, progress=False)
    return out


def without_floor(ds: Dataset, floor: str) -> Dataset:
    keep = [d for d in ds.database if d.floor != floor]
    return Dataset(f"{ds.name}-no{floor}", keep, [], {k: s for k, s in ds.scans.items() if s.floor != floor},
                   tuple(f for f in ds.query_floors if f != floor))


def query_set(key: str, a) -> list:
    import real_frames

    if key == "kitchen_rf":
        return real_frames.read_frames(a.kitchen, RF_QUERIES, as_queries=True).queries
    if key == "kitchen_tune":
        return real_frames.read_frames(a.kitchen, TUNE_QUERIES, as_queries=True).queries
    if key.startswith("sun3d"):  # "sun3d2": every 2nd frame (consecutive frames are near-duplicates)
        qs = load_source(sun3d_spec(a.sun3d), as_queries=True).queries
        return qs[:: int(key[5:] or 1)]
    from inloc.datasets.inloc_layout import read_inloc_layout

    preset, _, floor = key.partition("_")
    qs = read_inloc_layout(synthetic_building(Path(a.work), preset)).queries
    return [q for q in qs if not floor or q.floor == floor]


def database_source(key: str, a):
    """(source for build_database, in-memory Dataset to give the Localizer or None)."""
    import real_frames

    if key == "sun3d":
        return sun3d_spec(a.sun3d), None
    if key == "kitchen_tune":
        return SourceSpec(kind="rgbd", root=str(Path(a.kitchen).resolve()), frames=TUNE_DB), None
    if key.startswith("kitchen_"):
        split = {"s20": "sparse20", "s10": "sparse10", "d2": "dense"}.get(key[8:], "wide" + key[9:])
        qc = np.array([q.pose.center for q in query_set("kitchen_rf", a)])
        src, _ = real_frames.split_source(split, a.kitchen, "600:1000", qc, 2)
        return src, (src if isinstance(src, Dataset) else None)
    from inloc.datasets.inloc_layout import read_inloc_layout

    preset, _, rest = key.partition("_")
    root = synthetic_building(Path(a.work), preset)
    if not rest:
        return root, None
    ds = without_floor(read_inloc_layout(root), rest[2:])
    return ds, ds


# ------------------------------------------------------------------------------------- run
def run(a) -> None:
    work = Path(a.work)
    (work / "logs").mkdir(parents=True, exist_ok=True)
    names = a.cases.split(",") if a.cases else [c.name for c in CASES]
    for c in [c for c in CASES if c.name in names]:
        t = time.perf_counter()
        src, ds = database_source(c.db, a)
        db_dir = work / "db" / c.db
        if not Store(db_dir).is_complete:
            print(f"[{time.strftime('%H:%M:%S')}] building {c.db}", flush=True)
            build_database(src, get_config(a.preset), db_dir, progress=False)
        queries = query_set(c.queries, a)
        if a.max_queries and a.max_queries < len(queries):
            queries = [queries[i] for i in np.linspace(0, len(queries) - 1, a.max_queries).round().astype(int)]
        log = work / "logs" / f"{slug(c.name)}.log.jsonl"
        ref = {q.name: {"q": q.pose.quaternion.tolist(), "t": q.pose.t.tolist()} for q in queries if q.pose is not None}
        (work / "logs" / f"{slug(c.name)}.ref.json").write_text(json.dumps(ref))
        print(f"[{time.strftime('%H:%M:%S')}] {c.name}: {len(queries)} queries", flush=True)
        loc = Localizer(db_dir, get_config(a.preset), dataset=ds)
        done = sum(1 for _ in open(log)) if log.is_file() else 0
        for i in range(0, len(queries), 5):  # batches of 5: progress in the output, resumable log
            loc.localize_batch(queries[: i + 5], None, log_path=log, progress=False)
            print(f"   {min(i + 5, len(queries))}/{len(queries)} ({time.perf_counter() - t:.0f} s)", flush=True)
        res = read_log(log)
        print(f"[{time.strftime('%H:%M:%S')}] {c.name}: done, {sum(r.localized for r in res)} localized "
              f"(was {done} in the log), {time.perf_counter() - t:.0f} s", flush=True)


# ---------------------------------------------------------------------------------- replay
def load_case(work: Path, c: Case) -> tuple[list[LocalizationResult], dict[str, Pose]] | None:
    log = work / "logs" / f"{slug(c.name)}.log.jsonl"
    if not log.is_file():
        return None
    ref = json.loads((work / "logs" / f"{slug(c.name)}.ref.json").read_text())
    return read_log(log), {k: Pose.from_qt(v["q"], v["t"]) for k, v in ref.items()}


def replay(results, ref, mapped: bool, cfg: Config) -> dict:
    """Re-decide every logged query with ``cfg.acceptance``: accepted right / accepted wrong / n."""
    right = wrong = 0
    for r in results:
        if not r.candidates:
            continue
        d = decide([c.evidence() for c in r.candidates], cfg.acceptance, use_pv=cfg.pv.enabled)
        if not d.accepted:
            continue
        pose = r.candidates[d.best_index].pose
        ok = False
        if mapped and r.query in ref:
            dt, dr = pose_error(ref[r.query], pose)
            ok = dt <= CORRECT[0] and dr <= CORRECT[1]
        right += ok
        wrong += not ok
    return {"n": len(results), "right": right, "wrong": wrong}


def config_from(a) -> Config:
    cfg = get_config(a.preset)
    for kv in a.set or []:
        k, v = kv.split("=", 1)
        cfg = cfg.replace(**{k: json.loads(v) if v not in ("inf", "-inf") else float(v)})
    return cfg


def table(a) -> None:
    work = Path(a.work)
    cfg = config_from(a)
    base = get_config(a.preset).replace(**{"acceptance.distinct_views": "image", "acceptance.min_coverage": 0.0,
                                           "acceptance.strong_coverage": float("inf")}) if a.compare_old else None
    print("| case | role | queries | " + ("old rule: right / wrong accepted | " if base else "")
          + "rule: right accepted | wrong accepted |")
    print("|---|---|---|" + ("---|" if base else "") + "---|---|")
    for c in CASES:
        got = load_case(work, c)
        if got is None:
            continue
        s = replay(*got, c.mapped, cfg)
        old = ""
        if base is not None:
            o = replay(*got, c.mapped, base)
            old = f"{o['right']} / {o['wrong']} | "
        right = f"{s['right']}" if c.mapped else "-"
        print(f"| {c.name} | {c.role} | {s['n']} | {old}{right} | {s['wrong']} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=("run", "table", "sweep"))
    p.add_argument("--work", default="/tmp/inloc_unmapped")
    p.add_argument("--kitchen", default=KITCHEN)
    p.add_argument("--sun3d", default=SUN3D)
    p.add_argument("--cases", default=None, help="comma list of case names (default: all, in order)")
    p.add_argument("--preset", default="default")
    p.add_argument("--max-queries", type=int, default=None)
    p.add_argument("--set", action="append", help="replay with acceptance.KEY=VALUE (JSON value)")
    p.add_argument("--compare-old", action="store_true", help="table: also the rule before issue 17")
    p.add_argument("--plot", default=None)
    a = p.parse_args()
    {"run": run, "table": table, "sweep": lambda a: sweep(a)}[a.command](a)


def sweep(a) -> None:
    raise SystemExit("sweep: not yet")


if __name__ == "__main__":
    main()
