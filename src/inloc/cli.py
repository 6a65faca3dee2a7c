"""The ``inloc`` command line: thin wrappers, each a call into the Python API.

Each subcommand is registered by a ``_cmd_<name>(sub)`` function below that adds its parser and sets
``func``; keep the work in the library, not here.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from pathlib import Path

from . import __version__
from .baselines.ablation import ROWS, run_ablation
from .build import build_database
from .config import build_time_keys, get_config
from .datasets.queries import is_hloc_intrinsics, load_queries
from .datasets.results import read_results
from .datasets.source import load_source, make_spec
from .datasets.synthetic import generate
from .demo import run_demo
from .distributed import build_database_distributed, client_for, localize_distributed
from .errors import InLocError
from .evaluation import metrics
from .evaluation.metrics import load_reference
from .evaluation.plots import plot_recall_curves
from .evaluation.report import write_report
from .interchange import database_records, result_records
from .interchange.hloc import write_pairs
from .localizer import Localizer
from .retrieval.evaluate import evaluate_retrieval_cli
from .runlog import read_log
from .store import Store

EXIT_CODES = """exit codes: 0 done (every query localized or rejected); 1 done, but one or more queries failed
(their reasons are in the log); 2 an error stopped the command (the message names the file and the
problem); 130 interrupted (Ctrl-C), 143 terminated (SIGTERM): every process the run started is ended, and
everything finished so far is on disk: re-run the same command to resume"""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C, so the same clean-up runs (workers ended, log closed)."""


def _on_sigterm(signum, frame):
    raise Terminated()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="inloc", description="Indoor visual localization (InLoc) toolbox.", epilog=EXIT_CODES
    )

    p.add_argument("--version", action="version", version=f"inloc {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, fn in sorted(globals().items()):
        if name.startswith("_cmd_") and callable(fn):
            fn(sub)
    return p


def main(argv: list[str] | None = None) -> int:

    args = build_parser().parse_args(argv)
    old = None
    if threading.current_thread() is threading.main_thread():
        old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.func(args) or 0)
    except InLocError as e:
        print(f"inloc: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        print(
            "inloc: " + ("terminated" if isinstance(e, Terminated) else "interrupted") + "; what finished is on "
            "disk: re-run the same command to resume",
            file=sys.stderr,
        )
        code = 143 if isinstance(e, Terminated) else 130
        if argv is None:  # the `inloc` process itself: end now. A stream thread still inside a query's native
            # code (the workers are ended, the log is closed) would abort the interpreter's shutdown.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        return code
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def _cmd_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="score a results file against reference poses; print the table")
    p.add_argument("--results", required=True, help="results file: name qw qx qy qz tx ty tz per line")
    p.add_argument(
        "--reference",
        required=True,
        help="results-format file, InLoc-layout folder (query/reference_poses.txt) or RGB-D frames folder",
    )
    _add_rgbd_args(p, "when --reference is a frames folder: its colour-camera poses")
    p.add_argument("--floors", help="'name floor' per line (per-floor tables)")
    p.add_argument("--plot", help="write recall curves to this PNG")
    p.add_argument("--config", default="default", help="preset name or config .json (evaluation section)")

    def run(a) -> int:

        reference, floors = metrics.load_reference(a.reference, a.frames, **_rgbd_calibration(a))
        if a.floors:
            floors = metrics.read_floors(a.floors)
        report = metrics.evaluate(read_results(a.results), reference, floors, get_config(a.config).evaluation)
        print(metrics.format_table(report))
        if a.plot:
            print(f"curves -> {plot_recall_curves({Path(a.results).name: report}, a.plot)}")
        return 0

    p.set_defaults(func=run)


# ------------------------------------------------------------------------------- build / localize
def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--preset", default="default", help="configuration preset (default | fast | paper) or a config .json file"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set retrieval.top_k=50 (repeatable); the value is parsed "
        "to the key's type (int, float, true/false, none, a,b,c for tuples, or one of the choices) "
        "and checked; unknown keys and bad values stop with an error, and so do keys fixed at build time "
        "(retrieval.method, retrieval.densevlad.*, dense.*, image.*) at localize / serve",
    )


def _config_from_args(args: argparse.Namespace):
    """The preset with the ``--set`` overrides, each parsed to its field's type and validated."""

    cfg = get_config(args.preset)
    over = {}
    for kv in args.set:
        if "=" not in kv:
            raise InLocError(f"--set expects KEY=VALUE, got {kv!r}")
        k, v = kv.split("=", 1)
        over[k.strip()] = v
    return cfg.replace_text(over) if over else cfg


RGBD_CALIBRATION = ("color_intrinsics", "depth_intrinsics", "depth_to_color", "registered", "camera")


def _rgbd_kwargs(a) -> dict:
    """A command's RGB-D frames arguments (``_add_rgbd_args``) as ``make_spec`` / ``load_queries`` keywords."""
    return {
        "frames": a.frames,
        **{k: getattr(a, k) for k in RGBD_CALIBRATION},
        "skip_bad": bool(getattr(a, "skip_bad", False)),
    }


def _rgbd_calibration(a) -> dict:
    """Only the calibration the command was given (``make_spec`` keywords; for reference poses)."""
    return {k: getattr(a, k) for k in RGBD_CALIBRATION if getattr(a, k, None) not in (None, False)}


def _add_rgbd_args(p: argparse.ArgumentParser, what: str) -> None:
    g = p.add_argument_group(f"RGB-D frames ({what})")
    g.add_argument("--frames", help="frame selection START:STOP:STEP (Python slice over frame numbers)")
    g.add_argument(
        "--color-intrinsics",
        help="colour camera: 3x3 K text file or fx,fy,cx,cy (required unless "
        "--registered or --camera names the calibration)",
    )
    g.add_argument(
        "--camera",
        choices=["7scenes"],
        help="a named calibration for frames that come without one: "
        "7scenes = the 7-Scenes Kinect (colour fx 532.57 fy 531.54 cx 320 cy 240, depth -> colour "
        "extrinsic below); without it, --color-intrinsics or --registered, a frames folder is refused",
    )
    g.add_argument(
        "--depth-intrinsics",
        help="depth camera: 3x3 K file or fx,fy,cx,cy (default: camera-intrinsics.txt of the folder)",
    )
    g.add_argument(
        "--depth-to-color",
        help="depth -> colour extrinsic: 'tx,ty,tz' metres or a 4x4 file "
        "t with X_colour = R X_depth + t (default: 7-Scenes Kinect, t = -(2.3, 0.6, 1.1) cm, i.e. "
        "-0.023,-0.006,-0.011: the published offset is the colour centre in the depth frame)",
    )
    g.add_argument(
        "--registered",
        action="store_true",
        help="depth is already registered to the colour camera (default: off, because Kinect-style "
        "data has separate sensors and reading 3D at the same pixel biases poses by ~3 deg)",
    )


def _add_dask_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("parallelism (local processes; or dask.distributed, extra inloc[distributed])")
    g.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local worker processes (default: the CPU cores, at most 4; each holds its own caches, "
        "~1-2 GB; localize: this process is one of them); with --scheduler local: the dask workers",
    )
    g.add_argument(
        "--scheduler",
        help="dask scheduler address, e.g. tcp://host:8786 (a dask-jobqueue cluster), "
        "or 'local' for a local dask cluster of --workers processes",
    )


def _workers(a: argparse.Namespace) -> int:
    return a.workers if a.workers else max(1, min(4, os.cpu_count() or 1))


def _dask_client(a: argparse.Namespace):

    return client_for(None if a.scheduler == "local" else a.scheduler, a.workers)


def _spec_from_args(root: str, args: argparse.Namespace):

    return make_spec(root, **_rgbd_kwargs(args))


def _cmd_build(sub) -> None:
    p = sub.add_parser(
        "build",
        help="build a localization database from a dataset folder",
        description="Compute global descriptors, the retrieval index and dense feature grids of "
        "every database image of SOURCE and store them under --out. SOURCE is an InLoc-layout "
        "folder (database/cutouts/..., e.g. a synthetic building), a 7-Scenes-style RGB-D frames "
        "folder (frame-N.color.jpg / .depth.png / .pose.txt, directly or under frames/) or a kapture "
        "with depth maps (sensors/records_depth.txt; or a folder of kaptures, one per floor). "
        "An interrupted build resumes when re-run with the same arguments. Bad inputs (a frame "
        "with a NaN or unreadable pose, a missing depth or .mat file, an unreadable or truncated "
        "image) are reported all together, each named, and the build stops (what was computed is "
        "kept); with --skip-bad they are left out, each with a warning.",
        epilog=EXIT_CODES,
    )
    p.add_argument("source")
    p.add_argument("--out", required=True, help="database folder to create")
    p.add_argument(
        "--skip-bad",
        action="store_true",
        help="leave out bad database inputs (each with a warning) instead of stopping; recorded in "
        "the store, so localization opens the dataset the same way",
    )
    _add_config_args(p)
    _add_rgbd_args(p, "when SOURCE is a frames folder")
    _add_dask_args(p)

    def run(a):

        spec, cfg = _spec_from_args(a.source, a), _config_from_args(a)
        if a.scheduler:
            with _dask_client(a) as client:
                store = build_database_distributed(spec, cfg, a.out, client)
        else:
            store = build_database(spec, cfg, a.out, workers=_workers(a))
        print(f"database ready: {store.root}")

    p.set_defaults(func=run)


def _load_queries(a, store):
    """``--queries`` (one image, a folder of images, an InLoc-layout, kapture or RGB-D frames folder) with the
    command's intrinsics and RGB-D arguments: ``inloc.datasets.queries.load_queries``."""

    intrinsics = getattr(a, "intrinsics", None)
    if getattr(a, "hloc_queries", None):
        if intrinsics:
            raise InLocError("give --intrinsics or --hloc-queries, not both")

        if not is_hloc_intrinsics(a.hloc_queries):
            raise InLocError(
                "not an hloc queries_with_intrinsics.txt (lines 'name MODEL width height params...')", a.hloc_queries
            )
        intrinsics = a.hloc_queries
    qs = load_queries(
        a.queries,
        intrinsics,
        **_rgbd_kwargs(a),
        query_camera=_config_from_args(a).query_camera,
        recursive=bool(getattr(a, "recursive", False)),
    )
    for name, why in qs.skipped:
        print(f"skipped {name}: {why}", file=sys.stderr)
    return qs


def _refuse_build_keys(a) -> None:
    """``--set`` of a key fixed at build time (the database's value is always used): an error naming it."""

    bad = build_time_keys(kv.split("=", 1)[0].strip() for kv in a.set)
    if bad:
        raise InLocError(
            f"--set {', '.join(bad)}: fixed when the database was built (retrieval.method, "
            "retrieval.densevlad.*, dense.*, image.* come from the database); rebuild with it "
            "(inloc build --set ...) instead"
        )


def _camera_summary(res) -> str | None:
    """'N of M queries used the default iPhone 7 camera: pass --intrinsics' (None when none did)."""
    n = sum(getattr(r, "camera_source", None) == "default" for r in res)
    if not n:
        return None
    return (
        f"{n} of {len(res)} queries used the default iPhone 7 camera (no intrinsics, no EXIF focal length): "
        "pass --intrinsics (fx,fy,cx,cy, a K file or an hloc queries_with_intrinsics.txt) if it is not one"
    )


def _cmd_localize(sub) -> None:
    p = sub.add_parser(
        "localize",
        help="localize query images against a built database",
        description="Localize queries and write the submission file (name qw qx qy qz tx ty tz, "
        "world->camera; rejected and failed queries are left out) plus a JSON-lines log with "
        "every stage's evidence (--out with .log.jsonl) and the config used (.config.json). "
        "QUERIES is one image, a folder of images (.jpg .jpeg .png .heic .heif .gif; every other "
        "entry is listed as skipped, with the reason), an InLoc-layout folder (its query/ images) or "
        "an RGB-D frames folder (poses in it are never read). Each log record says where its "
        "camera came from (camera_source: given, exif, layout, dataset, 7scenes, default). "
        "A query that cannot be read (not an "
        "image, empty, truncated, size contradicting its intrinsics) gets a 'failed' record with "
        "the reason; the others run. Existing files: the log is resumed (queries already in it "
        "are not run again; delete it to re-run them; a query whose image changed runs again; a "
        "log made with other settings or another database is refused: exit 2), the results file "
        "and .config.json are "
        "overwritten (atomically, at the end) with this run's queries. Two runs cannot write the "
        "same log at once (the second stops with an error).",
        epilog=EXIT_CODES,
    )
    p.add_argument("db", help="database folder made by `inloc build`")
    p.add_argument("--queries", required=True)
    p.add_argument(
        "--out",
        required=True,
        help="results file R.txt (overwritten at the end); its log R.log.jsonl is appended to and resumed",
    )
    p.add_argument(
        "--intrinsics",
        help="query intrinsics: 3x3 K file or fx,fy,cx,cy at the image size, or an "
        "hloc queries_with_intrinsics.txt (one camera per query; PINHOLE / SIMPLE_PINHOLE) (default: "
        "a layout's query/cameras.txt, the EXIF focal length, else InLoc's iPhone 7 intrinsics scaled "
        "to the image: the summary counts the queries that got it; each log record has camera_source)",
    )
    p.add_argument(
        "--hloc-queries",
        metavar="FILE",
        help="hloc queries_with_intrinsics.txt "
        "('name MODEL width height params', PINHOLE / SIMPLE_PINHOLE; distorted models fail their query)",
    )
    p.add_argument(
        "--recursive",
        action="store_true",
        help="a folder of images: its subfolders too (queries "
        "named by their path below QUERIES); without it each subfolder is listed as skipped",
    )
    p.add_argument(
        "--pairs-out",
        metavar="FILE",
        help="also write the retrieval shortlists as an hloc pairs file ('query_name db_name' per line, best first)",
    )
    p.add_argument("--floor", help="restrict retrieval to one floor/scene (one of the database's)")
    _add_config_args(p)
    _add_rgbd_args(p, "when QUERIES is a frames folder")
    _add_dask_args(p)

    def run(a):

        _refuse_build_keys(a)
        loc = Localizer(a.db, _config_from_args(a) if (a.set or a.preset != "default") else None)
        if a.floor:
            loc.check_floor(a.floor)
            loc.config = loc.config.replace(**{"retrieval.restrict_to_floor": a.floor})
        queries = _load_queries(a, loc.store)
        if a.scheduler:
            with _dask_client(a) as client:
                res = localize_distributed(a.db, queries, client, loc.config, a.out)
        else:
            res = loc.localize_batch(queries, a.out, workers=_workers(a))
        counts = {s: sum(r.status == s for r in res) for s in ("localized", "rejected", "failed")}
        print(f"{len(res)} queries: " + ", ".join(f"{v} {k}" for k, v in counts.items()) + f" -> {a.out}")
        summary = _camera_summary(res)
        if summary:
            print(summary)
        if a.pairs_out:
            print(f"pairs -> {write_pairs(a.pairs_out, res)}")
        for r in res:
            if r.status == "failed":
                print(f"  failed: {r.query}: {r.reason}", file=sys.stderr)
        return 1 if counts["failed"] else 0

    p.set_defaults(func=run)


# ------------------------------------------------------------------------------- service (issue 15)
def _cmd_serve(sub) -> None:
    p = sub.add_parser(
        "serve",
        help="run the HTTP localization service (and its web page) on a database",
        description="Load the database once and answer POST /localize (multipart image, optional "
        "intrinsics fx,fy,cx,cy and floor) with the pose as JSON; GET /health, GET /map; a web "
        "page at /. Needs the extra inloc[serve] (FastAPI, uvicorn). Limits (config section serve, "
        "--set serve.KEY=VALUE): Host header in allowed_hosts (default: localhost, 127.0.0.1, ::1 "
        "and --host; else 400); max_connections open connections (over it the longest-waiting "
        "idle one is closed); request headers within header_timeout_s (10 s) and 16 KiB; body "
        "max_upload_mb (20 MB, kept in memory) within body_timeout_s (60 s); max_waiting (4) "
        "requests queued, more get 503 at once; max_pixels per image (decoded on the worker, not "
        "on the event loop); intrinsics are numbers only and must be plausible (query_camera."
        "min_fov_deg / max_fov_deg / max_focal_aspect); recent results as previews within "
        "keep_results_mb. A database changed on disk while serving answers 503 (restart).",
    )
    p.add_argument("db", help="database folder made by `inloc build`")
    p.add_argument("--host", help="bind address (default: serve.host = 127.0.0.1, this machine only)")
    p.add_argument("--port", type=int, help="port (default: serve.port = 8000)")
    p.add_argument("--example", help="an image the web page offers as 'try the example' (read once at start)")
    _add_config_args(p)

    def run(a):
        from .service import check_port, create_app, serve

        _refuse_build_keys(a)
        scfg = _config_from_args(a).serve  # the port is checked before the database loads (seconds to minutes)
        host, port = a.host or scfg.host, a.port if a.port is not None else scfg.port
        check_port(host, port)
        loc = Localizer(a.db, _config_from_args(a) if (a.set or a.preset != "default") else None)
        print(f"inloc serve: {len(loc.db)} database images, preset {loc.config.name} -> http://{host}:{port}/")
        serve(create_app(loc, example=a.example, host=host), host, port, scfg)

    p.set_defaults(func=run)


def _cmd_query(sub) -> None:
    p = sub.add_parser(
        "query",
        help="send one image to a running `inloc serve`; print the answer",
        description="POST IMAGE to URL/localize and print status, pose (world->camera q t), "
        "camera centre and evidence; --json prints the full answer.",
    )
    p.add_argument("url", help="service address, e.g. http://127.0.0.1:8000")
    p.add_argument("image")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy of this image (default: the server's rule: EXIF / iPhone 7)")
    p.add_argument("--floor", help="restrict retrieval to one floor")
    p.add_argument("--json", action="store_true", help="print the whole JSON answer")

    def run(a) -> int:

        from .client import localize

        r = localize(a.url, a.image, a.intrinsics, a.floor)
        if a.json:
            print(json.dumps(r, indent=2))
        else:
            print(f"{r['query']}: {r['status']}" + (f" ({r['reason']})" if r.get("reason") else ""))
            if r.get("pose"):
                q, t = r["pose"]["q_wxyz"], r["pose"]["t"]
                print(
                    "pose world->camera q wxyz "
                    + " ".join(f"{v:.6f}" for v in q)
                    + "  t "
                    + " ".join(f"{v:.4f}" for v in t)
                )
                print(
                    "camera centre "
                    + " ".join(f"{v:.4f}" for v in r["camera_center"])
                    + f"  floor {r['floor']}  database image {r['database_image']}"
                )
            print(
                f"inliers {r['inliers']}  inlier ratio {r['inlier_ratio']:.3f}  DensePV {r['pv_score']:.4f}  "
                f"server {r['timings'].get('server_total', 0):.2f} s"
            )
        return 0 if r["status"] == "localized" else 1

    p.set_defaults(func=run)


def _cmd_export(sub) -> None:
    p = sub.add_parser(
        "export",
        help="write database camera poses or localization results as COLMAP / kapture",
        description="FORMAT colmap: a text model per floor (OUT/<floor>/cameras.txt, images.txt, "
        "empty points3D.txt; pycolmap). FORMAT kapture: a kapture per floor (OUT/<floor>/sensors/"
        "sensors.txt, trajectories.txt, records_camera.txt; --depth adds records_depth.txt and .depth "
        "maps, which makes it a source for `inloc build`). Poses are world->camera in both, as ours. "
        "What: --db (its database images) or --log / --results (localized queries; cameras from "
        "the run's .log.jsonl; with --db, results go to their database image's floor). "
        "Needs the extra inloc[interchange] (pycolmap, kapture).",
    )
    p.add_argument("format", choices=["colmap", "kapture"])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--db", help="database folder made by `inloc build`")
    p.add_argument("--log", help="the .log.jsonl of `inloc localize`")
    p.add_argument("--results", help="a results file of `inloc localize` (its .log.jsonl must lie beside it)")
    p.add_argument("--all", action="store_true", help="results: rejected queries' best poses too")
    p.add_argument("--depth", action="store_true", help="kapture of --db: with depth maps (from the database XYZ)")
    p.add_argument(
        "--images",
        default="link",
        choices=["link", "copy", "none"],
        help="kapture of --db: database images under records_data/ as symlinks, copies or not at all",
    )

    def run(a):

        if bool(a.log) == bool(a.results) and not a.db:
            raise InLocError("export what? give --db, or --log / --results (one of them)")
        floor_of = {}
        if a.db:
            store = Store(a.db)
            store.require_complete()
            ds = load_source(store.read_source())
            names = [r["name"] for r in store.read_names()]
            floor_of = {d.name: d.floor for d in ds.database}
        if a.log or a.results:
            log = Path(a.log) if a.log else Path(a.results).with_suffix(".log.jsonl")
            if not log.is_file():
                raise InLocError("no .log.jsonl beside the results file (cameras come from it); pass --log", log)
            res = read_log(log, superseded=False)
            if a.results:
                keep = read_results(a.results)
                res = [r for r in res if r.query in keep]
            recs = result_records(res, floor_of, localized_only=not a.all)
        else:
            recs = database_records(ds, names, with_depth=a.depth and a.format == "kapture")
        if a.format == "colmap":
            from .interchange.colmap import write_colmap

            dirs = write_colmap(a.out, recs)
        else:
            from .interchange.kapture_io import write_kapture

            dirs = write_kapture(a.out, recs, images=a.images if a.db and not (a.log or a.results) else "none")
        print(f"{len(recs)} posed images -> " + ", ".join(str(d) for d in dirs))

    p.set_defaults(func=run)


def _cmd_report(sub) -> None:
    p = sub.add_parser(
        "report",
        help="write a static HTML report of a localization run",
        description="Per query: the query, the chosen database image with the PnP inlier matches, "
        "the view synthesized from the estimated pose, the DensePV error map and the pose error; "
        "a summary with recall curves and the table. Open OUT/index.html in a browser.",
    )
    p.add_argument("db", help="database folder the run used")
    p.add_argument("--log", required=True, help="the .log.jsonl written by `inloc localize`")
    p.add_argument("--reference", help="reference poses: results-format file or a dataset folder with poses")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--max-queries", type=int, default=60, help="queries shown in the per-query table")
    _add_rgbd_args(p, "when --reference is a frames folder: its colour-camera poses")
    p.add_argument(
        "--queries",
        help="the --queries the run localized, when they are not the database's own "
        "dataset (e.g. a folder of photos): their images are drawn in the per-query table",
    )

    def run(a):

        ref, floors = load_reference(a.reference, a.frames, **_rgbd_calibration(a)) if a.reference else ({}, {})
        images = None
        if a.queries:
            images = {q.name: q.image_path for q in load_queries(a.queries, recursive=True, camera="7scenes")}
        out = write_report(
            read_log(a.log, superseded=False),
            Localizer(a.db),
            ref,
            floors,
            a.out,
            max_queries=a.max_queries,
            query_images=images,
        )
        print(f"report: {out}")

    p.set_defaults(func=run)


def _cmd_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="synthetic building -> build -> localize -> evaluate -> report",
        description="Generate the synthetic `demo` building (2 query floors + 1 confuser floor), build "
        "the database, localize its queries, print the recall table and write an HTML report. "
        "About 10 minutes on 2 cores.",
    )
    p.add_argument("--out", default="demo_out")
    p.add_argument("--building", default="demo", help="synthetic building preset (tiny | demo)")
    p.add_argument("--seed", type=int, default=0)
    _add_config_args(p)

    def run(a):

        run_demo(Path(a.out), a.building, a.seed, _config_from_args(a))

    p.set_defaults(func=run)


# ------------------------------------------------------------------------------- baselines (issue 8)
def _cmd_ablation(sub) -> None:

    p = sub.add_parser(
        "ablation",
        help="the paper's comparison table (baselines vs InLoc) on a built database",
        description="Run the paper's rows (Table 1 / Figure 5): Direct 2D-3D; BoW+SparsePE(+DensePV); "
        "DenseVLAD-or-NetVLAD + SparsePE(+DensePV); + DensePE(+DensePV) on QUERIES against the "
        "database DB, and write OUT/table.md, table.csv, curves.png, results/<row>.txt and "
        "errors.json. Sparse database features are cached in DB/baselines/.",
    )
    p.add_argument("db", help="database folder made by `inloc build`")
    p.add_argument("--queries", required=True, help="as for `inloc localize`; must come with reference poses")
    p.add_argument("--reference", help="reference poses (default: from --queries, e.g. an InLoc-layout folder)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--rows", nargs="+", choices=ROWS, help="subset of rows (default: all)")
    p.add_argument("--limit", type=int, help="only the first N queries")
    p.add_argument("--intrinsics", help="query intrinsics (as for `inloc localize`)")
    _add_config_args(p)
    _add_rgbd_args(p, "when QUERIES is a frames folder")

    def run(a):

        cfg = _config_from_args(a) if (a.set or a.preset != "default") else None
        queries = _load_queries(a, Store(a.db))
        ref, floors = load_reference(a.reference or a.queries, a.frames, **_rgbd_calibration(a))
        queries = [q for q in queries if q.name in ref][: a.limit]
        ref = {q.name: ref[q.name] for q in queries}  # --limit: evaluate the queries that ran
        res = run_ablation(a.db, queries, ref, a.out, cfg, floors, a.rows)
        print(res.table)
        print(f"-> {res.out_dir}")

    p.set_defaults(func=run)


def _cmd_synth(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="generate the synthetic building (InLoc layout with exact ground truth)",
        description="Generate a synthetic indoor building: floors with rooms, corridors and "
        "furniture, RGBD panoramic scans cut into 36 views each, and changed query views with "
        "reference poses, written in the InLoc layout at --out (complete or absent).",
    )
    p.add_argument(
        "--preset",
        default="demo",
        help="tiny (unit tests), demo (make demo), medium (~2k cutouts, scale sweep) or large (InLoc scale)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder (must not exist unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--workers", type=int, default=2, help="threads writing cutouts (output does not depend on it)")

    def run(a):

        print(generate(a.preset, a.seed, a.out, overwrite=a.overwrite, workers=a.workers))

    p.set_defaults(func=run)


def _cmd_evaluate_retrieval(sub) -> None:
    p = sub.add_parser(
        "evaluate-retrieval",
        help="recall@N of the configured retriever on an InLoc-layout dataset",
        description="Fit the configured global describer (DenseVLAD by default) on the database, "
        "shortlist every query and print recall@N against the co-visibility ground "
        "truth (queries need reference poses).",
    )
    p.add_argument("dataset", help="InLoc-layout folder (e.g. written by `inloc synth`)")
    p.add_argument("--top", type=int, help="shortlist length (default: retrieval.top_k)")
    p.add_argument("--restrict-floor", action="store_true", help="search only the query's floor")
    p.add_argument("--json", help="also write the full result (ranks per query) to this JSON file")
    _add_config_args(p)

    def run(a):

        print(evaluate_retrieval_cli(a.dataset, _config_from_args(a), a.top, a.restrict_floor, a.json))

    p.set_defaults(func=run)


if __name__ == "__main__":
    sys.exit(main())
