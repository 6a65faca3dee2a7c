"""dask.distributed adapters over ``build_database`` and batch localization (extra ``inloc[distributed]``).

Work is split into one task per shard of database images (build) and one task per query (localize).
Workers only compute; the calling process is the single writer of the store, the results file and the
log, so a distributed run produces exactly the files of a single-process run. Results are written as
tasks finish, so a lost worker, a failing task or an interrupt loses nothing that finished, and a re-run
resumes (the store's missing shards; the queries not in the log).

Point it at a cluster with ``--scheduler tcp://host:8786`` (e.g. a ``dask-jobqueue`` SLURMCluster's
``scheduler_address``), or ``--workers N`` for a local cluster on this machine.
"""
from __future__ import annotations

import contextlib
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


def dask_shard_mapper(client, retries: int = 2):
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
            raise InLocError(f"{len(failed)} feature shard(s) failed (the others are stored; fix and re-run to "
                             "resume): " + "; ".join(f"shard {i}: {m}" for i, m in sorted(failed.items())))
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
                         results_path: str | Path | None = None, progress: bool = True,
                         log_path: str | Path | None = None):
    """Localize ``queries`` with one dask task each; results in query order, written by this process.

    Like ``Localizer.localize_batch``: every finished query is appended to the JSON-lines log as it
    completes (same format and lock, ``inloc.runlog``); queries already in the log are not run again. A task
    that raised, or whose worker was lost for good (``KilledWorker``), gives that query a 'failed' record with
    the reason (evidence ``distributed_task_failed``: such records are run again on resume). An interrupt
    cancels the remaining tasks and leaves everything finished on disk."""
    from dask.distributed import as_completed
    from tqdm import tqdm

    from .localizer import LocalizationResult, Localizer
    from .runlog import TASK_FAILED, RunLog

    loc = Localizer(db_dir, config)  # validates the store here, and gives the effective config
    loc.close()
    cfg_json = json.dumps(loc.config.to_dict())
    log_path = Path(log_path) if log_path else (Path(results_path).with_suffix(".log.jsonl")
                                                if results_path else None)
    out: list = [None] * len(queries)
    with (RunLog(log_path) if log_path is not None else contextlib.nullcontext()) as log:
        done = log.done if log is not None else {}
        todo = []
        for k, q in enumerate(queries):
            if q.name in done:
                out[k] = done[q.name]
            else:
                todo.append(k)
        db = str(Path(db_dir).resolve())
        futures = {client.submit(_localize_task, db, cfg_json, queries[k], pure=False): k for k in todo}
        try:
            for fut in tqdm(as_completed(list(futures)), total=len(futures), desc="localize", disable=not progress):
                k = futures.pop(fut)
                try:
                    r = LocalizationResult.from_json(fut.result())
                except Exception as e:  # the task raised or its worker was lost: this query fails alone
                    r = LocalizationResult(queries[k].name, "failed", reason=f"distributed task failed: "
                                           f"{type(e).__name__}: {e}", evidence={TASK_FAILED: type(e).__name__},
                                           camera=queries[k].camera)
                out[k] = r
                if log is not None:
                    log.write(r)
        except BaseException:  # KeyboardInterrupt: stop the cluster's work; the log holds what finished
            client.cancel(list(futures))
            raise
        if results_path is not None:
            results_path = Path(results_path)
            write_results(results_path, {r.query: r.pose for r in out if r.localized})
            loc.config.save(results_path.with_suffix(".config.json"))
    return out
