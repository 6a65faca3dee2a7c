"""dask.distributed back-ends for ``build_database`` and batch localization (extra ``inloc[distributed]``).

Work is split into one task per shard of database images (build: a ``ShardMapper``, ``inloc.build``) and
one task per query (localize: a ``Backend``, ``inloc.batch``). Workers only compute; the calling process is
the single writer of the store, the results file and the log (the build's and ``inloc.batch.run_batch``'s
own paths), so a distributed run produces exactly the files of a single-process run. Results are written as
tasks finish, so a lost worker, a failing task or an interrupt loses nothing that finished, and a re-run
resumes (the store's missing shards; the queries not in the log).

Point it at a cluster with ``--scheduler tcp://host:8786`` (e.g. a ``dask-jobqueue`` SLURMCluster's
``scheduler_address``), or ``--workers N`` for a local cluster on this machine.
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

from .batch import Backend, run_batch
from .build import ShardMapper, build_database, compute_shard
from .config import Config
from .datasets.model import Query
from .errors import InLocError
from .localizer import Localizer
from .results import LocalizationResult
from .runlog import TASK_FAILED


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
        cluster = LocalCluster(n_workers=workers or 2, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _shard_task(i: int, images, config: Config, describer) -> tuple[int, list]:
    return i, compute_shard(images, config, describer)


def dask_shard_mapper(client, retries: int = 2) -> ShardMapper:
    """A ``map_shards`` for ``build_database`` that runs each shard as a dask task.

    Shards are yielded as they finish (the caller writes each one atomically, so an interrupt or a crash
    leaves only whole shards: a re-run computes the missing ones). A shard whose worker was lost (dask
    reschedules it itself first; ``KilledWorker`` after ``distributed.scheduler.allowed-failures``) or that
    failed for another reason than bad input is resubmitted up to ``retries`` times; shards with bad input
    (``InLocError``) are not retried. Failed shards are reported together, after every other shard is done.
    """
    from dask.distributed import as_completed

    def mapper(tasks, config, describer):
        if not tasks:
            return
        cfg_f, desc_f = client.scatter([config, describer], broadcast=True)
        images = dict(tasks)
        submit = lambda i: client.submit(_shard_task, i, images[i], cfg_f, desc_f, pure=False)  # noqa: E731
        futures = {submit(i): i for i in images}
        tries = {i: 0 for i in images}
        failed: dict[int, str] = {}
        ac = as_completed(list(futures))
        try:
            for fut in ac:
                i = futures.pop(fut)
                try:
                    yield fut.result()
                except InLocError as e:
                    failed[i] = str(e)
                except Exception as e:  # lost worker, cancelled, or a library failure: recompute it
                    if tries[i] < retries:
                        tries[i] += 1
                        nf = submit(i)
                        futures[nf] = i
                        ac.add(nf)
                    else:
                        failed[i] = f"{type(e).__name__}: {e}"
        except BaseException:  # an interrupt (or the caller stopping): leave no work behind
            client.cancel(list(futures))
            raise
        if failed:
            raise InLocError(
                f"{len(failed)} feature shard(s) failed (the others are stored; fix and re-run to "
                "resume): " + "; ".join(f"shard {i}: {m}" for i, m in sorted(failed.items()))
            )

    return mapper


def build_database_distributed(source, config, out_dir, client, **kw):
    """``build_database`` with each feature shard a dask task (``dask_shard_mapper``)."""
    return build_database(source, config, out_dir, map_shards=dask_shard_mapper(client), **kw)


_WORKER_LOCALIZERS: dict[tuple, Localizer] = {}


def _localize_task(db_dir: str, config_json: str, query: Query) -> dict:
    """Runs on a worker: one Localizer per (database, config) per worker process, reused across queries."""
    key = (db_dir, config_json)
    if key not in _WORKER_LOCALIZERS:
        _WORKER_LOCALIZERS[key] = Localizer(db_dir, Config.from_dict(json.loads(config_json)))
    return _WORKER_LOCALIZERS[key].localize(query).to_json()


def dask_backend(client, db_dir: str | Path, config: Config) -> Backend:
    """A batch ``Backend`` (``inloc.batch``) with one dask task per query, yielding results as tasks finish. A
    task that raised, or whose worker was lost for good (``KilledWorker``), gives that query a 'failed' record
    with the reason (evidence ``distributed_task_failed``: run again on resume). An interrupt, or the consumer
    stopping, cancels the remaining tasks."""
    cfg_json = json.dumps(config.to_dict())
    db = str(Path(db_dir).resolve())

    def run(queries: Sequence[Query]) -> Iterator[LocalizationResult]:
        from dask.distributed import as_completed

        futures = {client.submit(_localize_task, db, cfg_json, q, pure=False): q for q in queries}
        try:
            for fut in as_completed(list(futures)):
                q = futures.pop(fut)
                try:
                    yield LocalizationResult.from_json(fut.result())
                except Exception as e:  # the task raised or its worker was lost: this query fails alone
                    yield LocalizationResult(
                        q.name,
                        "failed",
                        reason=f"distributed task failed: {type(e).__name__}: {e}",
                        evidence={TASK_FAILED: type(e).__name__},
                        camera=q.camera,
                    )
        except BaseException:  # KeyboardInterrupt, or closed early: stop the cluster's work
            client.cancel(list(futures))
            raise

    return run


def localize_distributed(
    db_dir: str | Path,
    queries: Sequence[Query],
    client,
    config: Config | None = None,
    results_path: str | Path | None = None,
    progress: bool = True,
    log_path: str | Path | None = None,
) -> list[LocalizationResult]:
    """Localize ``queries`` with one dask task each (``dask_backend``): ``inloc.batch.run_batch``'s log,
    resumption and results file, written by this process; results in query order."""
    loc = Localizer(db_dir, config)  # validates the store here, and gives the effective config
    loc.store.check_shards()
    database = loc.store.identity()
    loc.close()
    return run_batch(
        queries,
        dask_backend(client, db_dir, loc.config),
        loc.config,
        results_path,
        log_path,
        progress,
        database=database,
    )
