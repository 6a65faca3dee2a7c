"""dask.distributed adapters over ``build_database`` and batch localization (extra ``inloc[distributed]``).

Work is split into one task per shard of database images (build) and one task per query (localize).
Workers only compute; the calling process is the single writer of the store, the results file and the
log, so a distributed run produces exactly the files of a single-process run.

Point it at a cluster with ``--scheduler tcp://host:8786`` (e.g. a ``dask-jobqueue`` SLURMCluster's
``scheduler_address``), or ``--workers N`` for a local cluster on this machine.
"""
from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

from .config import Config
from .datasets.model import Query
from .datasets.results import write_results
from .errors import InLocError


@contextmanager
def client_for(scheduler: str | None = None, workers: int | None = None) -> Iterator[object]:
    """A dask Client to ``scheduler``, or to a new LocalCluster of ``workers`` single-threaded processes."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InLocError("dask.distributed is not installed: pip install 'inloc[distributed]'") from None
    if scheduler:
        client = Client(scheduler)
        cluster = None
    else:
        cluster = LocalCluster(n_workers=workers or 2, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _shard_task(i: int, images, config: Config, describer) -> tuple[int, list]:
    from .localizer import compute_shard

    return i, compute_shard(images, config, describer)


def dask_shard_mapper(client):
    """A ``map_shards`` for ``build_database`` that runs each shard as a dask task."""
    from dask.distributed import as_completed

    def mapper(tasks, config, describer):
        if not tasks:
            return
        cfg_f, desc_f = client.scatter([config, describer], broadcast=True)
        futures = [client.submit(_shard_task, i, imgs, cfg_f, desc_f, pure=False) for i, imgs in tasks]
        for fut in as_completed(futures):
            yield fut.result()
    return mapper


def build_database_distributed(source, config, out_dir, client, **kw):
    from .localizer import build_database

    return build_database(source, config, out_dir, map_shards=dask_shard_mapper(client), **kw)


_WORKER_LOCALIZERS: dict[tuple, object] = {}


def _localize_task(db_dir: str, config_json: str, query: Query) -> dict:
    """Runs on a worker: one Localizer per (database, config) per worker process, reused across queries."""
    from .localizer import Localizer

    key = (db_dir, config_json)
    if key not in _WORKER_LOCALIZERS:
        _WORKER_LOCALIZERS[key] = Localizer(db_dir, Config.from_dict(json.loads(config_json)))
    return _WORKER_LOCALIZERS[key].localize(query).to_json()


def localize_distributed(db_dir: str | Path, queries: Sequence[Query], client, config: Config | None = None,
                         results_path: str | Path | None = None, progress: bool = True):
    """Localize ``queries`` with one dask task each; results in query order, written by this process."""
    from dask.distributed import as_completed
    from tqdm import tqdm

    from .localizer import LocalizationResult, Localizer

    loc = Localizer(db_dir, config)  # validates the store here, and gives the effective config
    cfg_json = json.dumps(loc.config.to_dict())
    futures = {client.submit(_localize_task, str(Path(db_dir).resolve()), cfg_json, q, pure=False): k
               for k, q in enumerate(queries)}
    out: list = [None] * len(queries)
    for fut in tqdm(as_completed(futures), total=len(futures), desc="localize", disable=not progress):
        out[futures[fut]] = LocalizationResult.from_json(fut.result())
    if results_path is not None:
        results_path = Path(results_path)
        write_results(results_path, {r.query: r.pose for r in out if r.localized})
        from .datasets.imageio import write_text

        write_text(results_path.with_suffix(".log.jsonl"), "".join(json.dumps(r.to_json()) + "\n" for r in out))
        loc.config.save(results_path.with_suffix(".config.json"))
    return out
