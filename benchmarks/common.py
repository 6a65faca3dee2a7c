"""What the benchmark scripts share: the inloc API they use, the repeated command-line arguments, the
redkitchen real-frame splits, synthetic building / database caching, measuring helpers and table printing.

The scripts import it as ``from common import ...``: ``python benchmarks/<script>.py`` puts ``benchmarks/`` first
on ``sys.path``. No script imports another one; anything two scripts need lives here.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

# The inloc API of the benchmarks, imported in this one place. The top-level package exports these names once
# inloc/localizer.py is split (results / build / localizer / batch); older trees (``cost.py profile --old-tree``,
# ``cost.py cpu`` run per tree, tools/refactor_check.sh against an earlier commit) only have inloc.localizer.
try:
    from inloc import Config, LocalizationResult, Localizer, build_database, get_config, read_log
except ImportError:
    from inloc.config import Config, get_config
    from inloc.localizer import LocalizationResult, Localizer, build_database, read_log

from inloc.datasets.model import Dataset, Query
from inloc.datasets.rgbd_frames import SEVEN_SCENES_KINECT as KINECT
from inloc.datasets.rgbd_frames import parse_frame_range, read_rgbd_frames
from inloc.datasets.source import SourceSpec
from inloc.store import Store

__all__ = [
    "Config",
    "LocalizationResult",
    "Localizer",
    "build_database",
    "get_config",
    "read_log",
    "Dataset",
    "Query",
    "SourceSpec",
    "Store",
    "KINECT",
    "KITCHEN",
    "SUN3D",
    "DB_FRAMES",
    "QUERY_FRAMES",
    "WIDE_STEP",
    "SPLITS",
    "parser",
    "add_data",
    "add_work",
    "add_presets",
    "add_preset",
    "add_set",
    "add_json",
    "add_max_queries",
    "parse_value",
    "parse_sets",
    "apply_sets",
    "spread",
    "read_frames",
    "real_queries",
    "query_centres",
    "wide_database",
    "split_source",
    "split_dataset",
    "first_scans",
    "growing_subset",
    "synth_subset",
    "ensure_building",
    "ensure_database",
    "median_time",
    "cpu_s",
    "maxrss_mib",
    "dir_bytes",
    "md_header",
    "md_row",
]

# Default data folders of the scripts that have one (the machine these benchmarks were measured on)
KITCHEN = "/work/shared/data/7scenes-redkitchen"
SUN3D = "/work/shared/data/sun3d-studyroom-a"


# ------------------------------------------------------------------------------------------ arguments
def parser(doc: str | None, **kw) -> argparse.ArgumentParser:
    """An ArgumentParser whose help is the script's docstring, verbatim."""
    return argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter, **kw)


def add_data(
    p,
    *aliases: str,
    required: bool = False,
    default: str | None = None,
    help: str = "7-Scenes-style RGB-D frames folder (e.g. 7scenes-redkitchen)",
) -> None:
    """``--data DIR`` (``a.data``); ``aliases`` keep the older spellings of a script (e.g. ``--rgbd``)."""
    p.add_argument("--data", *aliases, dest="data", required=required, default=default, help=help)


def add_work(p, default: str, help: str = "scratch folder: databases and logs are cached here (a rerun resumes)"):
    p.add_argument("--work", default=default, help=help)


def add_presets(p, default: str = "default,fast") -> None:
    p.add_argument("--presets", default=default, help="comma-separated config presets (inloc.config.get_config)")


def add_preset(p, default: str = "default") -> None:
    p.add_argument("--preset", default=default, help="config preset (inloc.config.get_config)")


def add_set(p, help: str | None = None, **kw) -> None:
    """``--set KEY=VALUE`` (repeatable) config overrides; read them with ``parse_sets`` / ``apply_sets``."""
    kw.setdefault("action", "append")
    kw.setdefault("default", [])
    p.add_argument(
        "--set",
        metavar="KEY=VALUE",
        help=help
        or "config override, e.g. pnp.input=homography_inliers "
        "(repeatable; VALUE parsed as JSON, inf/-inf as floats, else a string)",
        **kw,
    )


def add_json(p, help: str = "write every summary here (JSON)") -> None:
    p.add_argument("--json", default=None, help=help)


def add_max_queries(p, help: str = "evenly spread subset of the queries") -> None:
    p.add_argument("--max-queries", type=int, default=None, help=help)


def parse_value(v: str):
    """A ``--set`` value: JSON (``1``, ``true``, ``[1, 2]``, ``"x"``), ``inf`` / ``-inf``, else the string itself."""
    if v in ("inf", "-inf"):
        return float(v)
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def parse_sets(items: Sequence[str] | None) -> dict:
    """``["a.b=1", "c.d=x"]`` -> ``{"a.b": 1, "c.d": "x"}``."""
    out = {}
    for item in items or ():
        key, sep, val = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        out[key] = parse_value(val)
    return out


def apply_sets(cfg: Config, items: Sequence[str] | None) -> Config:
    over = parse_sets(items)
    return cfg.replace(**over) if over else cfg


def spread(items: Sequence, n: int | None) -> list:
    """``n`` items evenly spread over ``items`` (first and last included); all of them when ``n`` is None."""
    if not n or n >= len(items):
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]


# ---------------------------------------------------------------------------------- real-frame splits
# Redkitchen (7-Scenes) relocalisation splits, used by accuracy_real.py, accuracy_config.py, cost.py, unmapped.py,
# stage_densepe.py and stage_retrieval.py. Database = a stretch of frames 600-999, queries = frames 300-449 every
# 5th (30): the stretches are >= 150 frames apart (no near-identical neighbours) yet the camera revisits the same
# kitchen, so every query has database views of its surface (0.3-1.0 m from the nearest database camera, median
# 0.75 m): a relocalisation, not a tracking test.
#   dense     every 2nd database frame (200)
#   sparseK   every K-th database frame (K = 10: 40, K = 20: 20): InLoc's scans are sparse on purpose
#   wideD     only the database frames (every WIDE_STEP-th of 600-999) whose camera centre is >= D m from EVERY
#             query camera (D = 0.75: 126 of every 2nd, D = 1.0: 67): the hard split
# Calibration: SEVEN_SCENES_KINECT (depth registered into colour with the published offset); queries are the
# colour-camera poses of their frames.
DB_FRAMES = "600:1000"
QUERY_FRAMES = "300:450:5"
WIDE_STEP = 2
SPLITS = "dense,sparse10,sparse20,wide0.75,wide1.0"


def read_frames(root: str, frames: str | range, as_queries: bool = False) -> Dataset:
    """RGB-D frames ``frames`` (``START:STOP[:STEP]`` or a range) with the redkitchen (Kinect) calibration."""
    sel = parse_frame_range(frames) if isinstance(frames, str) else frames
    return read_rgbd_frames(
        root, sel, KINECT.color_camera, KINECT.depth_camera, KINECT.depth_to_color, as_queries=as_queries
    )


def real_queries(root: str, frames: str = QUERY_FRAMES) -> list[Query]:
    """The split's queries (frames 300-449 every 5th), with their reference poses."""
    return read_frames(root, frames, as_queries=True).queries


def query_centres(queries) -> np.ndarray:
    return np.array([q.pose.center for q in queries])


def wide_database(
    root: str, centres: np.ndarray, d_min: float, db_frames: str = DB_FRAMES, step: int = WIDE_STEP
) -> tuple[Dataset, list]:
    """(every ``step``-th frame of ``db_frames``, those of its database images >= ``d_min`` m from every camera
    centre in ``centres``)."""
    sl = parse_frame_range(db_frames)
    ds = read_frames(root, f"{sl.start}:{sl.stop}:{step}")
    C = np.array([d.pose.center for d in ds.database])
    dist = np.linalg.norm(C[:, None] - centres[None], axis=2).min(axis=1)
    return ds, [d for d, di in zip(ds.database, dist) if di >= d_min]


def split_source(
    split: str, root: str, db_frames: str = DB_FRAMES, centres: np.ndarray | None = None, wide_step: int = WIDE_STEP
):
    """(SourceSpec | Dataset, description) of one database split. Dense / sparse: a ``SourceSpec`` of the frames;
    wide: an in-memory Dataset (give it to both ``build_database`` and ``Localizer(dataset=...)``); ``centres``:
    the query cameras (default: those of ``real_queries(root)``)."""
    sl = parse_frame_range(db_frames)
    start, stop = sl.start, sl.stop
    if split == "dense" or split.startswith("sparse"):
        step = 2 if split == "dense" else int(split[len("sparse") :])
        frames = f"{start}:{stop}:{step}"
        return SourceSpec(kind="rgbd", root=str(Path(root).resolve()), frames=frames), f"frames {frames}"
    if split.startswith("wide"):
        d_min = float(split[len("wide") :])
        if centres is None:
            centres = query_centres(real_queries(root))
        ds, keep = wide_database(root, centres, d_min, db_frames, wide_step)
        if not keep:
            raise SystemExit(f"{split}: no database frame is >= {d_min} m from every query")
        scans = {d.scan: ds.scans[d.scan] for d in keep}
        return (
            Dataset(ds.name, keep, [], scans, ds.query_floors),
            f"frames {start}:{stop}:{wide_step} >= {d_min} m from every query ({len(keep)} of {len(ds.database)})",
        )
    raise SystemExit(f"unknown split {split!r}")


def split_dataset(split: str, root: str, queries) -> Dataset:
    """The split's database as an in-memory Dataset (dense / sparse ones read from their frames)."""
    src, _ = split_source(split, root, DB_FRAMES, query_centres(queries), WIDE_STEP)
    return src if isinstance(src, Dataset) else read_frames(root, src.frames)


# -------------------------------------------------------------------------------- synthetic buildings
def first_scans(ds: Dataset, n: int) -> list[str]:
    """The first whole scans of ``ds`` (in order) totalling <= ``n`` database images (at least one scan)."""
    count: dict[str, int] = {}
    for d in ds.database:
        count[d.scan] = count.get(d.scan, 0) + 1
    keep, tot = [], 0
    for s in count:  # scans in order of first appearance
        if keep and tot + count[s] > n:
            break
        keep.append(s)
        tot += count[s]
    return keep


def growing_subset(ds: Dataset, n: int) -> Dataset:
    """The first whole scans of ``ds`` totalling <= n cutouts (at least one scan), with all of ``ds``'s queries."""
    keep = first_scans(ds, n)
    db = [d for d in ds.database if d.scan in set(keep)]
    return Dataset(ds.name, db, ds.queries, {s: ds.scans[s] for s in keep if s in ds.scans}, ds.query_floors)


def synth_subset(building: str, db_limit: int | None, n_queries: int | None) -> tuple[Dataset, list]:
    """(Dataset, queries) of an InLoc-layout building: with ``db_limit``, its first whole scans up to that many
    cutouts (the first views of the first scan when one scan is more) and the queries of their floors;
    ``n_queries`` evenly spread queries."""
    from inloc.datasets.inloc_layout import read_inloc_layout

    ds = read_inloc_layout(building)
    if db_limit and db_limit < len(ds.database):
        keep = first_scans(ds, db_limit)
        db = [d for d in ds.database if d.scan in keep][:db_limit]
        floors = {d.floor for d in db}
        qs = [q for q in ds.queries if q.floor in floors]
        ds = Dataset(
            ds.name,
            db,
            qs,
            {s: ds.scans[s] for s in keep if s in ds.scans},
            tuple(f for f in ds.query_floors if f in floors),
        )
    return ds, spread(ds.queries, n_queries)


def ensure_building(out: str | Path, preset: str, seed: int = 0, **overrides) -> Path:
    """A synthetic building (``inloc.datasets.synthetic.generate``) in ``out``, generated unless already there."""
    from inloc.datasets.synthetic import generate
    from inloc.datasets.synthetic.config import get_preset

    out = Path(out)
    if not (out / "synthetic" / "building.json").is_file():
        generate(get_preset(preset).replace(**overrides), seed=seed, out=out, progress=False)
    return out


def ensure_database(source, config, db_dir: str | Path, **kw) -> float | None:
    """Build the database ``db_dir`` unless it is complete; the build's wall seconds, None when reused."""
    if Store(db_dir).is_complete:
        return None
    t = time.perf_counter()
    build_database(source, config, db_dir, progress=False, **kw)
    return time.perf_counter() - t


# ---------------------------------------------------------------------------------------- measuring
def median_time(fn: Callable[[], object], n: int) -> float:
    """Median wall seconds of ``n`` calls of ``fn``."""
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def cpu_s(children: bool = False) -> float:
    """User + system CPU seconds of this process (all threads); ``children``: plus its finished children's."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    s = r.ru_utime + r.ru_stime
    if children:
        k = resource.getrusage(resource.RUSAGE_CHILDREN)
        s += k.ru_utime + k.ru_stime
    return s


def maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def dir_bytes(path: str | Path, pattern: str = "**/*") -> int:
    return sum(p.stat().st_size for p in Path(path).glob(pattern) if p.is_file())


# -------------------------------------------------------------------------------------------- tables
def md_header(*cols: str) -> str:
    """A markdown table header: ``| a | b |`` and its ``|---|---|`` line."""
    return "| " + " | ".join(cols) + " |\n" + "|" + "---|" * len(cols)


def md_row(*cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"
