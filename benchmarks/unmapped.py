"""Unmapped places: does the acceptance rule say "not localized" when the query's place is not in the map?
(issue 17; thresholds held out, issue 16 item 5)

    python benchmarks/unmapped.py run    --work /tmp/unmapped [--cases NAME;NAME] [--kitchen DIR] [--sun3d DIR]
    python benchmarks/unmapped.py table  --work /tmp/unmapped [--set acceptance.KEY=VALUE ...] [--preset P]
    python benchmarks/unmapped.py sweep  --work /tmp/unmapped [--role report] [--plot benchmarks/figures/unmapped_roc.png]
    python benchmarks/unmapped.py dump   --work /tmp/unmapped          # the best candidate's evidence, per query
    python benchmarks/unmapped.py import --work /tmp/unmapped --case NAME --log OLD.log.jsonl
    python benchmarks/unmapped.py lookalike --work /tmp/unmapped [--plot F.jpg]  # synthetic: what accepted answers matched
    python benchmarks/unmapped.py evidence  --work /tmp/unmapped   # other evidence on the accepted answers

Cases (``CASES``; database x queries; "unmapped" = no query's place is in the database, so EVERY accepted
answer is wrong):
  real, report:  kitchen databases from frames 600-999 (``s20`` every 20th = 20 frames, ``s10`` = 40, ``w0.75``
                 = of every 2nd frame those >= 0.75 m from every mapped query = the wide split of
                 benchmarks/accuracy_real.py, 127) x (mapped) its 30 queries 300-449 every 5th and
                 x (unmapped) all 50 SUN3D study-room frames (they span 0.55 m of camera path: neighbours are
                 near-duplicates); the SUN3D database (50 frames) x the 30 kitchen queries (unmapped).
  real, tune:    kitchen frames 300-599 every 6th (50) x (mapped) frames 600-999 every 16th (25), x (unmapped)
                 every 2nd SUN3D frame. Thresholds are chosen on these (and the synthetic tune cases) only.
  synthetic:     ``tiny`` (tune) and ``demo`` (report) buildings (seed 0): all queries against the whole
                 database (mapped), and the queries of floor F2 against a database WITHOUT F2's images and
                 scans (unmapped; F1 and the confuser F3 stay); demo: also F1's queries against that database.
                 ``demo`` shares one decor across floors (identical prints, doors, carpets: an F2 view of a
                 print that also hangs on F1 IS a view of F1's print, see ``lookalike``); ``demoU`` (report) is
                 the same building with its own decor per query floor (``SynthConfig.decor``): the
                 well-posed unmapped case.
Databases, JSON-lines logs (every candidate's evidence: ``LocalizationResult.to_json``) and each case's
reference poses are cached in ``--work`` (a rerun resumes). ``table`` / ``sweep`` REPLAY the acceptance decision
from the logs (``CandidateResult.evidence`` -> ``inloc.verify.acceptance.decide``): any threshold costs nothing.
Correct = within 0.5 m / 10 deg of the reference (mapped queries); unmapped answers are wrong by construction.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import (
    KITCHEN,
    QUERY_FRAMES,
    SUN3D,
    Config,
    Dataset,
    LocalizationResult,
    Localizer,
    SourceSpec,
    Store,
    add_max_queries,
    add_preset,
    add_work,
    apply_sets,
    ensure_building,
    ensure_database,
    get_config,
    parser,
    query_centres,
    read_frames,
    read_log,
    split_source,
)
from inloc.datasets.source import load_source, make_spec
from inloc.geometry import Pose, pose_error
from inloc.verify.acceptance import decide

RF_QUERIES = QUERY_FRAMES  # the real-frame splits' queries (common.py; mapped, report)
TUNE_DB, TUNE_QUERIES = "300:600:6", "600:1000:16"
CORRECT = (0.5, 10.0)


@dataclass(frozen=True)
class Case:
    name: str
    db: str  # key of DATABASES
    queries: str  # key of QUERY_SETS
    mapped: bool
    role: str  # "tune" | "report"
    limit: int | None = None  # evenly spread subset of the queries (CPU budget of a shared 2-core box)
    lookalike: bool = False  # unmapped, but the database shows the same objects (``lookalike``): kept apart in totals


DATABASES = (
    "kitchen_s20",
    "kitchen_s10",
    "kitchen_d2",
    "kitchen_w0.75",
    "kitchen_tune",
    "sun3d",
    "tiny",
    "tiny_noF2",
    "demo",
    "demo_noF2",
    "demoU_noF2",
)
CASES = [
    Case("tiny/mapped", "tiny", "tiny", True, "tune"),
    Case("tiny/unmapped F2", "tiny_noF2", "tiny_F2", False, "tune"),
    Case("kitchen300-599/mapped", "kitchen_tune", "kitchen_tune", True, "tune"),
    Case("kitchen300-599/SUN3D", "kitchen_tune", "sun3d2", False, "tune"),
    Case("kitchen s20/mapped", "kitchen_s20", "kitchen_rf", True, "report"),
    Case("kitchen s20/SUN3D", "kitchen_s20", "sun3d", False, "report"),
    Case("SUN3D/kitchen", "sun3d", "kitchen_rf", False, "report"),
    Case("demo/mapped", "demo", "demo", True, "report"),
    Case("demo/unmapped F2", "demo_noF2", "demo_F2", False, "report", lookalike=True),
    Case("demo F1/mapped (db without F2)", "demo_noF2", "demo_F1", True, "report"),
    Case("demoU/unmapped F2", "demoU_noF2", "demoU_F2", False, "report"),
    Case("demoU F1/mapped (db without F2)", "demoU_noF2", "demoU_F1", True, "report"),
    Case("kitchen s10/mapped", "kitchen_s10", "kitchen_rf", True, "report"),
    Case("kitchen s10/SUN3D", "kitchen_s10", "sun3d", False, "report"),
    Case("kitchen w0.75/mapped", "kitchen_w0.75", "kitchen_rf", True, "report"),  # imported, see RESULTS
    Case("kitchen w0.75/SUN3D", "kitchen_w0.75", "sun3d", False, "report"),
]


def slug(s: str) -> str:
    return s.replace("/", "__").replace(" ", "_")


# ------------------------------------------------------------------------------------ data
def sun3d_spec(root: str) -> SourceSpec:
    k = str(Path(root).resolve() / "camera-intrinsics.txt")  # one K for colour and registered depth
    return SourceSpec(
        kind="rgbd", root=str(Path(root).resolve()), color_intrinsics=k, depth_intrinsics=k, registered=True
    )


# synthetic buildings (seed 0): key -> (preset, SynthConfig overrides). "demoU": the demo building with its own
# decor per query floor (``SynthConfig.decor``): F2 shares no texture or photograph with F1 / F3
BUILDINGS = {"tiny": ("tiny", {}), "demo": ("demo", {}), "demoU": ("demo", {"decor": "per_query_floor"})}


def synthetic_building(work: Path, key: str) -> Path:
    preset, over = BUILDINGS[key]
    return ensure_building(work / f"building_{key}", preset, seed=0, **over)


def without_floor(ds: Dataset, floor: str) -> Dataset:
    keep = [d for d in ds.database if d.floor != floor]
    return Dataset(
        f"{ds.name}-no{floor}",
        keep,
        [],
        {k: s for k, s in ds.scans.items() if s.floor != floor},
        tuple(f for f in ds.query_floors if f != floor),
    )


def query_set(key: str, a) -> list:
    if key == "kitchen_rf":
        return read_frames(a.kitchen, RF_QUERIES, as_queries=True).queries
    if key == "kitchen_tune":
        return read_frames(a.kitchen, TUNE_QUERIES, as_queries=True).queries
    if key.startswith("sun3d"):  # "sun3d2": every 2nd frame (consecutive frames are near-duplicates)
        qs = load_source(sun3d_spec(a.sun3d), as_queries=True).queries
        return qs[:: int(key[5:] or 1)]
    from inloc.datasets.inloc_layout import read_inloc_layout

    preset, _, floor = key.partition("_")
    qs = read_inloc_layout(synthetic_building(Path(a.work), preset)).queries
    return [q for q in qs if not floor or q.floor == floor]


def database_source(key: str, a):
    """(source for build_database, in-memory Dataset to give the Localizer or None)."""
    if key == "sun3d":
        return sun3d_spec(a.sun3d), None
    if key == "kitchen_tune":
        return SourceSpec(kind="rgbd", root=str(Path(a.kitchen).resolve()), frames=TUNE_DB), None
    if key.startswith("kitchen_"):
        split = {"s20": "sparse20", "s10": "sparse10", "d2": "dense"}.get(key[8:], "wide" + key[9:])
        src, _ = split_source(split, a.kitchen, centres=query_centres(query_set("kitchen_rf", a)))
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
    names = a.cases.split(";") if a.cases else [c.name for c in CASES]
    for c in [c for c in CASES if c.name in names]:
        t = time.perf_counter()
        src, ds = database_source(c.db, a)
        db_dir = work / "db" / c.db
        if not Store(db_dir).is_complete:
            print(f"[{time.strftime('%H:%M:%S')}] building {c.db}", flush=True)
            ensure_database(src, get_config(a.preset), db_dir)
        queries = query_set(c.queries, a)
        limit = min(x for x in (a.max_queries, c.limit, len(queries)) if x)
        if limit < len(queries):
            queries = [queries[i] for i in np.linspace(0, len(queries) - 1, limit).round().astype(int)]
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
        print(
            f"[{time.strftime('%H:%M:%S')}] {c.name}: done, {sum(r.localized for r in res)} localized "
            f"(was {done} in the log), {time.perf_counter() - t:.0f} s",
            flush=True,
        )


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


def dump(a) -> None:
    """One row per logged query: the best candidate's evidence under the replayed rule (for choosing rules)."""
    work = Path(a.work)
    cfg = config_from(a)
    keys = (
        "n_inliers",
        "inlier_ratio",
        "pv_score",
        "pv_margin",
        "n_agreeing",
        "n_agreeing_views",
        "coverage",
        "hull",
        "pv_mask_fraction",
    )
    print("case\tquery\tright\taccepted\t" + "\t".join(keys))
    for c in CASES:
        got = load_case(work, c)
        if got is None:
            continue
        results, ref = got
        for r in results:
            if not r.candidates:
                continue
            d = decide([x.evidence() for x in r.candidates], cfg.acceptance, use_pv=cfg.pv.enabled)
            if d.best_index is None:
                continue
            ok = False
            if c.mapped and r.query in ref:
                dt, dr = pose_error(ref[r.query], r.candidates[d.best_index].pose)
                ok = dt <= CORRECT[0] and dr <= CORRECT[1]
            vals = [d.evidence.get(k) for k in keys]
            print(
                f"{c.name}\t{r.query}\t{int(ok)}\t{int(d.accepted)}\t"
                + "\t".join("nan" if v is None else f"{v:.4g}" for v in vals)
            )


def lookalike(a) -> None:
    """Why a synthetic unmapped answer was accepted: the best candidate's PnP inliers, ray cast in the
    query's (known) scene at its reference pose, land on which textures, and does the database show those
    textures too? A texture that the database floors also carry (``shared``) is an identical object (the
    same print, door, books, carpet pattern): matches on it are the matches a right answer would have."""
    from inloc.datasets.inloc_layout import read_inloc_layout
    from inloc.datasets.synthetic.generate import load_building
    from inloc.datasets.synthetic.render import cast

    work = Path(a.work)
    cfg = config_from(a)
    tiles = []
    for c in CASES:
        got = load_case(work, c) if synthetic(c) and not c.mapped else None
        if got is None:
            continue
        results, ref = got
        key, _, rest = c.db.partition("_")
        b = load_building(synthetic_building(work, key))
        floor = rest[2:]
        db_mats = set()  # texture indices visible on the database's floors
        for f in b.floors:
            if f.name != floor:
                db_mats |= {int(m) for it in f.structure + f.furniture for m in np.unique(it.mat) if m >= 0}
        scene = b.query_scene(floor)
        queries = {q.name: q for q in query_set(c.queries, a)}
        db_images = read_inloc_layout(synthetic_building(work, key)).db_by_name()
        n_acc = n_shared = 0
        for r in results:
            d = decide([x.evidence() for x in r.candidates], cfg.acceptance, use_pv=cfg.pv.enabled)
            if not d.accepted or r.inlier_q_xy is None or r.db_name != r.candidates[d.best_index].db_name:
                continue
            pose = ref[r.query]
            dirs = r.camera.bearings(r.inlier_q_xy) @ pose.R  # camera -> world directions
            h = cast(scene, pose.center, dirs)
            mat = scene.face_mat[h.box[h.box >= 0], h.face[h.box >= 0]]
            shared = np.isin(mat, list(db_mats))
            names, counts = np.unique([b.materials[m].name for m in mat], return_counts=True)
            top = ", ".join(f"{n} {k / len(mat):.0%}" for n, k in sorted(zip(names, counts), key=lambda x: -x[1])[:3])
            n_acc += 1
            n_shared += shared.mean() >= 0.9
            print(f"{c.name}\t{r.query}\t{len(mat)} inliers\t{shared.mean():.0%} on textures the database shows\t{top}")
            tiles.append(
                [
                    (queries[r.query].load_image(), f"{floor} query {r.query}"),
                    (db_images[r.db_name].load_image(), f"accepted: {r.db_name.split('/')[-1]}"),
                ]
            )
        print(f"{c.name}: {n_acc} accepted, {n_shared} of them with >= 90 % of the inliers on shared textures")
    if a.plot and tiles:  # query | accepted database image, two pairs a row
        import cv2

        def tile(rgb, text):
            im = cv2.resize(np.ascontiguousarray(rgb[..., ::-1]), (240, 180), interpolation=cv2.INTER_AREA)
            cv2.rectangle(im, (0, 0), (239, 16), (255, 255, 255), -1)
            cv2.putText(im, text, (3, 12), 0, 0.4, (0, 0, 160), 1, cv2.LINE_AA)
            return im

        pairs = [np.hstack([tile(*p[0]), np.full((180, 4, 3), 255, np.uint8), tile(*p[1])]) for p in tiles]
        pairs += [np.full_like(pairs[0], 255)] * (len(pairs) % 2)
        rows = [
            np.vstack(
                [
                    np.hstack([pairs[i], np.full((180, 12, 3), 255, np.uint8), pairs[i + 1]]),
                    np.full((6, 2 * pairs[0].shape[1] + 12, 3), 255, np.uint8),
                ]
            )
            for i in range(0, len(pairs), 2)
        ]
        cv2.imwrite(a.plot, np.vstack(rows), [cv2.IMWRITE_JPEG_QUALITY, 85])
        print(f"figure: {a.plot}")


def evidence(a) -> None:
    """Candidate evidence for separating look-alike answers, measured on the ACCEPTED answers of every case
    (the best candidate re-rendered from its logged pose, DensePV as in ``inloc.verify.pv``):
    ``explained`` = fraction of the query's DensePV descriptor cells that are rendered and whose descriptor
    distance is below ``EXPLAINED_DIST`` (DensePV agreement over the whole query, not the median inside the
    mask); ``extent`` = fraction of the ``coverage_grid`` cells with >= 10 % of their descriptor centres
    rendered; ``out/in`` = median distance outside the cells holding PnP inliers over the median inside them
    (does the rest of the query agree as well as the matched object?); ``margin`` = the answer's PnP inliers
    over the most inliers of a candidate whose pose disagrees (a second verification: the runner-up view).
    Prints the range of each over right and over wrong accepted answers, per case."""
    from inloc.features.dense_sift import to_gray
    from inloc.verify.acceptance import agreeing
    from inloc.verify.pv import _prepare, _resize_to, normalize_masked, pv_descriptors
    from inloc.verify.render import render_camera, render_points

    work = Path(a.work)
    cfg = config_from(a)
    gx, gy = cfg.acceptance.coverage_grid
    print("case\tanswers\texplained\textent\tout/in\tmargin")
    for c in CASES:
        got = load_case(work, c) if not a.cases or c.name in a.cases.split(";") else None
        if got is None:
            continue
        results, ref = got
        src, ds = database_source(c.db, a)
        loc = Localizer(work / "db" / c.db, cfg, dataset=ds)
        queries = {q.name: q for q in query_set(c.queries, a)}
        db = {d.name: d for d in loc.db}
        rows: dict[str, list] = {"right": [], "wrong": []}
        for r in results:
            ev = [x.evidence() for x in r.candidates]
            d = decide(ev, cfg.acceptance, use_pv=cfg.pv.enabled)
            cand = r.candidates[d.best_index] if d.accepted else None
            if cand is None or r.inlier_q_xy is None or cand.db_name != r.db_name or r.query not in queries:
                continue
            ok = (
                c.mapped
                and r.query in ref
                and all(e <= b for e, b in zip(pose_error(ref[r.query], cand.pose), CORRECT))
            )
            rgb, cam = queries[r.query].load(cfg.image.max_side)
            rc = render_camera(cam, cfg.pv)
            gray = to_gray(_resize_to(rgb, rc.width, rc.height))
            ren = _prepare(
                render_points(*loc.points_for(db[cand.db_name], cand.pose), cand.pose, rc, cfg.pv.splat), cfg.pv
            )
            dr = pv_descriptors(normalize_masked(to_gray(ren.rgb), ren.mask), cfg.pv)
            dq = pv_descriptors(normalize_masked(gray, ren.mask), cfg.pv)
            inside = ren.mask[np.rint(dr.ys).astype(int)[:, None], np.rint(dr.xs).astype(int)[None, :]]
            err = np.linalg.norm(dq.desc - dr.desc, axis=-1)
            cy = (np.arange(len(dr.ys)) * gy // len(dr.ys))[:, None]  # coverage-grid cell of each descriptor
            cx = (np.arange(len(dr.xs)) * gx // len(dr.xs))[None, :]
            cell = np.broadcast_to(cy * gx + cx, inside.shape)
            rendered = np.bincount(cell[inside], minlength=gx * gy) / np.bincount(cell.ravel(), minlength=gx * gy)
            q = r.inlier_q_xy
            inl = np.zeros(gx * gy, bool)
            inl[
                np.clip(((q[:, 1] + 0.5) * gy / r.camera.height).astype(int), 0, gy - 1) * gx
                + np.clip(((q[:, 0] + 0.5) * gx / r.camera.width).astype(int), 0, gx - 1)
            ] = True
            e_in, e_out = err[inside & inl[cell]], err[inside & ~inl[cell]]
            sup = set(agreeing(ev, d.best_index, cfg.acceptance))
            rival = max([e.n_inliers for i, e in enumerate(ev) if e.pose is not None and i not in sup], default=0)
            rows["right" if ok else "wrong"].append(
                (
                    float(np.mean(inside & (err < EXPLAINED_DIST))),
                    float(np.mean(rendered >= 0.1)),
                    float(np.median(e_out) / np.median(e_in)) if len(e_in) and len(e_out) else float("nan"),
                    cand.n_inliers / max(rival, 1),
                )
            )
        loc.close()
        for k, v in rows.items():
            if v:
                v = np.array(v)
                print(
                    f"{c.name}\t{len(v)} {k}\t"
                    + "\t".join(f"{np.nanmin(v[:, j]):.2f}-{np.nanmax(v[:, j]):.2f}" for j in range(4)),
                    flush=True,
                )


EXPLAINED_DIST = 0.5  # ``evidence``: a DensePV descriptor distance below this "explains" the query cell


def import_log(a) -> None:
    """Import a log written before issue 17 (e.g. benchmarks/accuracy_real.py's) as case ``--case``: each
    candidate's database view (pose, floor, scan) is looked up by name in the case's database, and the
    best candidate's inlier coverage / hull computed from the logged inliers (``inlier_q_xy``). Other
    candidates' coverage stays 0: the rule only reads the best one's, so the replay is exact when
    the replayed best is the logged one (checked)."""
    from inloc.verify.acceptance import inlier_spread

    work = Path(a.work)
    c = next(c for c in CASES if c.name == a.case)
    src, ds = database_source(c.db, a)
    db = (ds if ds is not None else load_source(src if isinstance(src, SourceSpec) else make_spec(src))).db_by_name()
    cfg = get_config(a.preset)
    queries = query_set(c.queries, a)
    out = []
    for r in read_log(a.log):
        for cand in r.candidates:
            d = db[cand.db_name]
            cand.db_pose, cand.db_floor, cand.db_scan = d.pose, d.floor, d.scan
            if cand.db_name == r.db_name and r.inlier_q_xy is not None and r.camera is not None:
                cand.inlier_coverage, cand.inlier_hull = inlier_spread(
                    r.inlier_q_xy, r.camera.width, r.camera.height, cfg.acceptance.coverage_grid
                )
        out.append(r)
    names = {r.query for r in out}
    ref = {q.name: {"q": q.pose.quaternion.tolist(), "t": q.pose.t.tolist()} for q in queries if q.name in names}
    (work / "logs").mkdir(parents=True, exist_ok=True)
    (work / "logs" / f"{slug(c.name)}.ref.json").write_text(json.dumps(ref))
    with open(work / "logs" / f"{slug(c.name)}.log.jsonl", "w") as f:
        for r in out:
            f.write(json.dumps(r.to_json()) + "\n")
    print(f"imported {len(out)} queries of {a.log} as {c.name}")


def config_from(a) -> Config:
    return apply_sets(get_config(a.preset), a.set)


def table(a) -> None:
    """Replayed decisions per case: the configured rule (``--set``) and the same with the evidence
    counting of before issue 17 (``OLD_RULE``: every agreeing image votes, no coverage)."""
    work = Path(a.work)
    cfg = config_from(a)
    old = cfg.replace(**OLD_RULE)
    print(
        "| case | role | queries | before: right kept / wrong accepted | now: right kept / wrong accepted |\n"
        "|---|---|---|---|---|"
    )
    for c in CASES:
        got = load_case(work, c)
        if got is None:
            continue
        o, s = replay(*got, c.mapped, old), replay(*got, c.mapped, cfg)
        cell = lambda x: f"{x['right']} / {x['wrong']}" if c.mapped else f"- / **{x['wrong']}**"  # noqa: E731
        what = "" if c.mapped else " (unmapped, look-alike decor)" if c.lookalike else " (unmapped)"
        print(f"| {c.name}{what} | {c.role} | {s['n']} | {cell(o)} | {cell(s)} |")
    for role in ("tune", "report"):
        t_old, t = totals(work, old, role), totals(work, cfg, role)
        print(
            f"| **all {role}**{' (without the look-alike case)' if role == 'report' else ''} | | "
            f"{t['mapped']} mapped + {t['unmapped']} unmapped | "
            f"{t_old['right']} / {t_old['wrong_mapped'] + t_old['wrong_unmapped']} | "
            f"{t['right']} / {t['wrong_mapped'] + t['wrong_unmapped']} |"
        )


def main() -> None:
    p = parser(__doc__)
    p.add_argument("command", choices=("run", "table", "sweep", "dump", "import", "lookalike", "evidence"))
    p.add_argument("--log", help="import: a LocalizationResult JSON-lines log written before issue 17")
    p.add_argument("--case", help="import: the case it is a run of")
    add_work(p, "/tmp/inloc_unmapped")
    p.add_argument("--kitchen", "--data", dest="kitchen", default=KITCHEN, help="7-Scenes redkitchen frames folder")
    p.add_argument("--sun3d", default=SUN3D, help="SUN3D study-room frames folder")
    p.add_argument("--cases", default=None, help="';'-separated case names (default: all, in order)")
    add_preset(p)
    add_max_queries(p)
    p.add_argument("--set", action="append", help="replay with acceptance.KEY=VALUE (JSON value)")
    p.add_argument("--plot", default=None)
    p.add_argument("--role", default="report", choices=("tune", "report"), help="sweep: which cases")
    a = p.parse_args()
    {
        "run": run,
        "table": table,
        "sweep": lambda a: sweep(a),
        "dump": dump,
        "import": import_log,
        "lookalike": lookalike,
        "evidence": evidence,
    }[a.command](a)


# knobs swept one at a time around a rule (the others at that rule's values): (label, rule overrides, key, values)
OLD_RULE = {
    "acceptance.distinct_views": "image",
    "acceptance.min_coverage": 0.0,
    "acceptance.strong_coverage": float("inf"),
}  # = the defaults before issue 17
RATIOS = [0, 0.02, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.1, 0.12, 0.15, 0.2, 0.25, 0.3, 0.4]
COVERAGES = [0, 0.02, 0.04, 0.06, 0.08, 0.09, 0.1, 0.11, 0.12, 0.13, 0.15, 0.2, 0.25, 0.3, 0.4]
MARGINS = [1.0, 1.02, 1.05, 1.1, 1.15, 1.2, 1.3, 1.4, 1.6, 2.0]
SWEEPS = [
    ("before issue 17, min_pv_margin", OLD_RULE, "acceptance.min_pv_margin", MARGINS),
    ("now, min_pv_margin", {}, "acceptance.min_pv_margin", MARGINS),
    ("before issue 17, min_inlier_ratio", OLD_RULE, "acceptance.min_inlier_ratio", RATIOS),
    ("before issue 17, min_coverage", OLD_RULE, "acceptance.min_coverage", COVERAGES),
    ("now, strong_coverage", {}, "acceptance.strong_coverage", COVERAGES + [float("inf")]),
    ("now, min_coverage", {}, "acceptance.min_coverage", COVERAGES),
    ("now, strong_inlier_ratio", {}, "acceptance.strong_inlier_ratio", RATIOS + [float("inf")]),
]


def synthetic(c: Case) -> bool:
    return c.db.startswith(("tiny", "demo"))


def kind_of(c: Case) -> str:
    return "look-alike" if c.lookalike else "synthetic" if synthetic(c) else "real"


def totals(work: Path, cfg: Config, role: str, kind: str = "all") -> dict:
    """Summed replay over the cases of one role (``kind``: "all" (all but the look-alike case) | "real" |
    "synthetic" | "look-alike"): mapped right kept / mapped queries, wrong accepted."""
    t = {"right": 0, "mapped": 0, "wrong_mapped": 0, "wrong_unmapped": 0, "unmapped": 0}
    for c in CASES:
        keep = c.role == role and (kind_of(c) == kind or (kind == "all" and not c.lookalike))
        got = load_case(work, c) if keep else None
        if got is None:
            continue
        s = replay(*got, c.mapped, cfg)
        if c.mapped:
            t["right"] += s["right"]
            t["mapped"] += s["n"]
            t["wrong_mapped"] += s["wrong"]
        else:
            t["wrong_unmapped"] += s["wrong"]
            t["unmapped"] += s["n"]
    return t


def sweep(a) -> None:
    """Accepted-wrong vs kept-right as one threshold moves (the others fixed), on the ``--role`` cases."""
    work = Path(a.work)
    base = config_from(a)
    kinds = ("real", "synthetic", "look-alike")
    curves = []
    for label, over, key, values in SWEEPS:
        pts = []
        for v in values:
            cfg = base.replace(**{**over, key: v})
            t = {k: totals(work, cfg, a.role, k) for k in kinds}
            pts.append((v, t))
            print(
                f"{label} = {v:g}: "
                + "; ".join(
                    f"{k}: kept right {x['right']}/{x['mapped']}, accepted wrong {x['wrong_unmapped']}/{x['unmapped']} "
                    f"unmapped + {x['wrong_mapped']} mapped"
                    for k, x in t.items()
                ),
                flush=True,
            )
        curves.append((label, pts))
    chosen = {k: totals(work, base, a.role, k) for k in kinds}
    if a.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        def point(t: dict, kind: str) -> tuple[int, float, int, int]:
            """(accepted wrong, % mapped kept right, unmapped n, mapped n); the look-alike case has no mapped
            queries of its own: its panel pairs it with the synthetic mapped ones."""
            m = t["synthetic" if kind == "look-alike" else kind]
            return (
                t[kind]["wrong_unmapped"] + m["wrong_mapped"],
                100 * m["right"] / max(m["mapped"], 1),
                t[kind]["unmapped"],
                m["mapped"],
            )

        fig, axes = plt.subplots(1, 3, figsize=(18, 4.8))
        for ax, kind in zip(axes, kinds):
            for j, (label, pts) in enumerate(curves):
                xy = np.array([point(t, kind)[:2] for _, t in pts])
                ax.plot(
                    xy[:, 0] + 0.06 * (j - 2),
                    xy[:, 1],
                    "o-" if label.startswith("now") else "s--",
                    ms=3,
                    label=label,
                    alpha=0.8,
                )
            x, y, n_u, n_m = point(chosen, kind)
            ax.plot([x], [y], "k*", ms=14, label="chosen defaults")
            ax.set_xlabel(f"accepted wrong answers (of {n_u} unmapped + {n_m} mapped queries)")
            ax.set_ylabel("mapped queries kept right (%)")
            ax.set_title(f"{kind} {a.role} cases" + (" (mapped: the synthetic ones)" if kind == "look-alike" else ""))
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, loc="lower right")
        fig.suptitle("acceptance trade-off, one threshold moved at a time (benchmarks/unmapped.py sweep)")
        fig.tight_layout()
        Path(a.plot).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(a.plot, dpi=100)
        print(f"plot: {a.plot}")


if __name__ == "__main__":
    main()
