"""The database build: ``build_database`` computes and stores everything localization needs (``Store``).

Steps: the global describer learns what it learns first (``GlobalDescriber.learn``: DenseVLAD's vocabulary),
then every database image's dense grids, raw global descriptor and fine-cell world points go into feature
shards (``compute_shard``, on a pluggable shard mapper: this process, local worker processes, or dask via
``inloc.distributed``), then every scan's DensePV points, then the final global descriptors
(``learn_whitening`` / ``whiten``) and the retrieval index. Resumable at every step.
"""

from __future__ import annotations

import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import h5py
import numpy as np
from tqdm import tqdm

from .config import Config, get_config
from .datasets.imageio import atomic_path, write_text
from .datasets.model import DatabaseImage, Dataset
from .datasets.source import SourceSpec, load_source, make_spec
from .errors import InLocError
from .features.dense_sift import SiftMemo
from .features.grids import extract_grids, for_storage, grids_from_cnn_maps
from .features.grids import sift_requests as grid_sift_requests
from .pose.pnp import lift_points
from .retrieval import GlobalDescriber, make_global_describer
from .retrieval.densevlad import DenseVLAD, resize_max_side
from .retrieval.index import GlobalIndex
from .store import Store
from .threads import pin_library_threads
from .verify.points import bin_points, check_scans, shuffled

# ``map_shards(tasks, config, describer)``: computes the feature shards ``tasks`` = [(shard index, images)]
# anywhere and yields (shard index, records) in any order; the build's process writes them
ShardMapper = Callable[[list, Config, GlobalDescriber], Iterator[tuple[int, list]]]


def _check_same_config(store: Store, config: Config) -> None:
    if store.config_path.is_file():
        old = store.read_config().to_dict()
        new = config.to_dict()
        feat = lambda d: (d["retrieval"]["method"], d["retrieval"]["densevlad"], d["dense"], d["image"])  # noqa: E731
        if feat(old) != feat(new):  # query-time settings (top_k, thresholds) may change freely
            raise InLocError(
                "an unfinished or finished build with different feature settings is here; "
                "use another --out or delete it",
                store.root,
            )


def load_cnn(config: Config):
    """The VGG16/NetVLAD network when the config needs it (paper preset), else None. ONE instance serves
    the dense features and the global describer (``make_global_describer(cfg, cnn)``)."""
    if config.retrieval.method == "netvlad" or config.dense.kind == "vgg16":
        from .features.vgg16 import load_netvlad  # optional: torch

        return load_netvlad(config.retrieval.netvlad_weights, config.retrieval.netvlad_format)
    return None


def cnn_input(rgb: np.ndarray, config: Config) -> np.ndarray:
    """The image the CNN sees: long side at most ``image.max_side`` (antialiased), as the authors resize
    4032x3024 queries to 1600x1200; feature cells still map to ORIGINAL pixels (``grids_from_cnn_maps``)."""
    return resize_max_side(np.asarray(rgb), config.image.max_side)


def describe_image(rgb: np.ndarray, config: Config, describer, cnn, raw: bool, threads: int = 1) -> tuple:
    """(dense grids, global descriptor) of one image; one CNN pass serves both when a CNN is used, and
    without one the dense SIFT computations the two share are done once (``SiftMemo``), all of them first,
    on ``threads`` threads (the same values)."""
    glob = None
    if cnn is not None:
        maps = cnn.forward_all(cnn_input(rgb, config))
        g = (
            grids_from_cnn_maps(maps["conv3"], maps["conv5"], (rgb.shape[1], rgb.shape[0]), config.dense)
            if config.dense.kind == "vgg16"
            else extract_grids(rgb, config.dense)
        )
        glob = np.asarray(maps["global"], np.float32) if config.retrieval.method == "netvlad" else None
    memo = SiftMemo()
    vlad = glob is None and isinstance(describer, DenseVLAD)
    if threads > 1:
        memo.prefetch(
            (grid_sift_requests(rgb, config.dense) if cnn is None else [])
            + (describer.sift_requests(rgb) if vlad else []),
            threads,
        )
    if cnn is None:
        g = extract_grids(rgb, config.dense, memo=memo)
    if glob is None:
        kw = {"memo": memo, "threads": threads} if vlad else {}
        glob = describer.describe_raw(rgb, **kw) if raw else describer.describe(rgb, **kw)
    return g, glob


def build_database(
    source: str | Path | SourceSpec | Dataset,
    config: Config | str = "default",
    out_dir: str | Path = "db",
    shard_size: int = 32,
    progress: bool = True,
    max_shards: int | None = None,
    map_shards=None,
    workers: int = 1,
) -> Store:
    """Compute and persist everything localization needs. Resumable: re-running the same call after an
    interruption continues with the first missing shard. ``max_shards`` stops early (tests of resumption).

    ``source`` is a dataset folder (InLoc layout or RGB-D frames; auto-detected), a ``SourceSpec``, or an
    in-memory ``Dataset`` (then it is not re-openable by path: pass the same Dataset to ``Localizer``).
    ``map_shards(tasks, config, describer)`` may compute the shards elsewhere (``inloc.distributed``): it
    gets ``[(shard index, [DatabaseImage])]`` and yields ``(shard index, records)`` in any order.
    ``workers`` > 1 (without ``map_shards``): shards and scan points are computed by that many local
    processes (the same store, bit for bit: every record is computed alone).
    """
    config = get_config(config) if isinstance(config, str) else config
    store = Store(out_dir)
    store.root.mkdir(parents=True, exist_ok=True)
    _check_same_config(store, config)
    if isinstance(source, Dataset):
        dataset, spec = source, None
    else:
        spec = source if isinstance(source, SourceSpec) else make_spec(source)
        dataset = load_source(spec)
    dataset.require_database()
    check_scans(dataset, config.pv)  # a missing scan fails here, before hours of features
    db = dataset.database
    config.save(store.config_path)
    if spec is not None:
        store.write_json(store.source_path, spec.to_dict())
    store.write_json(store.names_path, [{"name": d.name, "floor": d.floor, "scan": d.scan} for d in db])
    store.write_build_info(shard_size, len(db), source=spec is not None)  # in-memory: no source.json

    cnn = load_cnn(config)
    if cnn is not None:
        store.pin_weights(cnn.source)  # localizing with another weights file is refused (``check_weights``)
    describer = _learned_describer(config, store, db, progress, cnn)
    n_shards = (len(db) + shard_size - 1) // shard_size
    todo = [i for i in range(n_shards) if not store.shard_path(i).is_file()]
    if max_shards is not None:
        todo = todo[:max_shards]
    tasks = [(i, db[i * shard_size : (i + 1) * shard_size]) for i in todo]
    with _worker_pool(workers if map_shards is None else 1) as pool:
        mapper = map_shards or (pool_mapper(pool) if pool is not None else in_process_mapper(cnn))
        bar = tqdm(total=len(db), desc="features", disable=not progress, initial=(n_shards - len(todo)) * shard_size)
        for i, recs in mapper(tasks, config, describer):  # the caller's process is the only writer
            store.write_shard(i, recs)
            bar.update(len(recs))
        bar.close()
        if any(not store.shard_path(i).is_file() for i in range(n_shards)):
            return store  # stopped early: unfinished, resumable
        _store_scan_points(store, dataset, config, progress, pool)
    _store_global(store, describer, db, n_shards)
    write_text(store.complete_path, time.strftime("%Y-%m-%dT%H:%M:%S") + "\n")
    return store


def _store_global(store: Store, describer: GlobalDescriber, db: Sequence[DatabaseImage], n_shards: int) -> None:
    """The final global descriptors (after what the describer learns from all raw ones: ``learn_whitening``)
    and their retrieval index, from the feature shards' raw descriptors."""
    names, raws = [], []
    for i in range(n_shards):
        n, r = store.read_shard_globals(i)
        names += n
        raws.append(r)
    if names != [d.name for d in db]:
        raise InLocError("feature shards do not match the dataset (was the dataset changed?); rebuild", store.root)
    raw = np.concatenate(raws)
    if describer.learn_whitening(raw):
        describer.save(store.describer_path)
    glob = describer.whiten(raw)
    with atomic_path(store.global_path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("global", data=glob)
    index = GlobalIndex(glob.shape[1])
    index.add(glob)
    index.save(store.index_path)


def _store_scan_points(store: Store, dataset: Dataset, config: Config, progress: bool, pool=None) -> None:
    """Every database scan's shuffled DensePV points into the store (``verify.points``); resumable."""
    if not config.pv.enabled:
        return
    names = [s for s in dict.fromkeys(d.scan for d in dataset.database if d.scan) if s in dataset.scans]
    todo = [s for s in names if not store.has_points(s)]
    scans = [dataset.scans[s] for s in todo]
    cap = [config.pv.max_points] * len(todo)
    points = pool.map(_scan_points, scans, cap) if pool is not None else map(_scan_points, scans, cap)
    for s, pts in tqdm(zip(todo, points), total=len(todo), desc="scan points", disable=not progress):
        store.write_points(s, *pts)
    if config.pv.cull_grid > 0:  # culling cells (``verify.points.Cells``), also for scans stored before them
        for s in tqdm(
            [s for s in names if store.has_points(s) and store.read_cells(s) is None],
            desc="scan cells",
            disable=not progress,
        ):
            store.write_cells(s, bin_points(store.read_points(s)[0], config.pv.cull_grid).arrays())


def _scan_points(scan, cap: int):
    return shuffled(*scan.load(), cap=cap)


@contextmanager
def _worker_pool(workers: int) -> Iterator[ProcessPoolExecutor | None]:
    """``workers`` > 1: a pool of that many local processes (spawned: no forked torch / OpenMP state),
    each with its libraries' thread pools pinned to one thread; else None."""
    if workers <= 1:
        yield None
        return
    with ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn"), initializer=pin_library_threads
    ) as pool:
        yield pool


def pool_mapper(pool: ProcessPoolExecutor) -> ShardMapper:
    """A ``ShardMapper`` on a local process pool: (shard index, records) as shards finish."""

    def mapper(tasks, config: Config, describer):
        futures = {pool.submit(compute_shard, imgs, config, describer): i for i, imgs in tasks}
        for f in as_completed(futures):
            yield futures[f], f.result()

    return mapper


def in_process_mapper(cnn=None) -> ShardMapper:
    """The in-process ``ShardMapper`` (``cnn``: the build's network, shared): every shard is computed; the
    bad images of all of them are reported together at the end (the good shards are written by then, so a
    fixed re-run resumes)."""

    def mapper(tasks, config: Config, describer):
        bad = []
        for i, imgs in tasks:
            try:
                recs = compute_shard(imgs, config, describer, cnn)
            except InLocError as e:
                bad.append(str(e))
                continue
            yield i, recs
        if bad:
            raise InLocError(
                "database images that cannot be read (fix or remove them, then run the build again; "
                "finished shards are kept):\n  " + "\n  ".join(bad)
            )

    return mapper


def _learned_describer(
    config: Config, store: Store, db: Sequence[DatabaseImage], progress: bool, cnn=None
) -> GlobalDescriber:
    """The global describer ready to give raw descriptors: what it learns before them (DenseVLAD: its
    vocabulary) is learned on a spread sample of the database first and saved, so a resumed build reuses it."""
    describer = make_global_describer(config, cnn)
    if not describer.learn_images:
        return describer
    if store.describer_path.is_file():
        return type(describer).load(store.describer_path)
    n = min(len(db), describer.learn_images)
    sample = np.unique(np.linspace(0, len(db) - 1, n).round().astype(int))
    describer.learn(list(_iter_images(db, sample, progress, "vocabulary")))
    describer.save(store.describer_path)
    return describer


def compute_shard(images: Sequence[DatabaseImage], config: Config, describer, cnn=None) -> list[tuple]:
    """Feature records (name, dense grids, raw global descriptor, world points at the fine cell centres)
    of a run of database images (``Store.write_shard``). Every image is tried: one InLocError lists all the
    images of the shard that could not be read."""
    if cnn is None and (config.retrieval.method == "netvlad" or config.dense.kind == "vgg16"):
        cnn = getattr(describer, "model", None) or load_cnn(config)  # a shipped NetVLAD describer's network
    out, bad = [], []
    for d in images:
        try:
            rgb, xyz = d.load_image(), d.load_xyz()
        except InLocError as e:
            bad.append(str(e))
            continue
        g, glob = describe_image(rgb, config, describer, cnn, raw=True)
        X, ok = lift_points(g.fine_xy, xyz, "nearest")
        X[~ok] = np.nan
        out.append((d.name, for_storage(g, config.dense.storage_dtype), glob, X.astype(np.float32)))
    if bad:
        raise InLocError("\n  ".join(bad))
    return out


def _iter_images(db: Sequence[DatabaseImage], idx: Iterable[int], progress: bool, desc: str):
    idx = list(idx)
    for i in tqdm(idx, desc=desc, disable=not progress):
        try:
            yield db[i].load_image()
        except InLocError:  # an unreadable image is reported with all the others by the feature shards
            continue
