"""Many queries: ONE path for the run log, resumption and the results file, over pluggable back-ends.

A back-end (``Backend``) is a function ``queries -> iterator of LocalizationResult`` that yields each result as
its query finishes, in any order: ``local_backend`` (this process; or this process plus local worker
processes) here, ``inloc.distributed.dask_backend`` on a dask cluster. ``run_batch`` does the rest, the same
for all of them: queries already in the log are skipped, every result is appended to the log (locked against
a second writer, ``inloc.runlog``) as it arrives, and the submission file and the config are written at the end.

Before any query runs: every name must be representable in the results file (``encode_name``), the outputs
must not lie inside a database folder, and a log being resumed must have been made with the same settings
and database (its header, ``inloc.runlog``). A query whose image file changed since its record (sha256) runs
again.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import queue as queue_mod
import threading
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator, Sequence

from tqdm import tqdm

from .config import Config
from .datasets.model import Dataset, Query
from .datasets.results import encode_name, write_results
from .errors import InLocError
from .results import LocalizationResult
from .runlog import TASK_FAILED, RunLog, make_header

if TYPE_CHECKING:  # the Localizer builds on this module (``Localizer.localize_batch``)
    from .localizer import Localizer

Backend = Callable[[Sequence[Query]], Iterator[LocalizationResult]]


def default_log_path(results_path: str | Path | None, log_path: str | Path | None) -> Path | None:
    """The log: ``log_path``, else next to the results file (``.log.jsonl``), else none."""
    if log_path:
        return Path(log_path)
    return Path(results_path).with_suffix(".log.jsonl") if results_path else None


def query_sha256(q: Query) -> str | None:
    """sha256 of the query's image file (of its pixels for an in-memory query); None when it cannot be read
    (the query then fails on its own when it runs)."""
    import hashlib

    rgb = getattr(q, "rgb", None)
    if rgb is not None:
        return hashlib.sha256(rgb.tobytes()).hexdigest()
    try:
        h = hashlib.sha256()
        with open(q.image_path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 22), b""):
                h.update(block)
        return h.hexdigest()
    except (OSError, TypeError):
        return None


def check_outputs(*paths: str | Path | None) -> None:
    """InLocError when an output path lies inside a database folder (it would overwrite the store's files)."""
    for p in paths:
        if p is None:
            continue
        for d in Path(p).resolve().parents:
            if (d / "build.json").is_file() and (d / "names.json").is_file():
                raise InLocError(
                    f"--out is inside the database folder {d}: it would overwrite the database's "
                    "own files; write the results elsewhere",
                    p,
                )


def run_batch(
    queries: Sequence[Query],
    backend: Backend,
    config: Config,
    results_path: str | Path | None = None,
    log_path: str | Path | None = None,
    progress: bool = True,
    database: dict | None = None,
) -> list[LocalizationResult]:
    """Results of ``queries`` (in their order) computed by ``backend``; one failure never stops the batch.

    Writes the submission file (localized queries only, as the benchmark expects; rewritten whole, atomically,
    at the end) with ``config`` next to it (``.config.json``), and a JSON-lines log of every query's evidence
    (appended and flushed as each query finishes; locked against a second writer). Resumable: queries already
    in the log are not run again (an interrupt loses nothing finished; records of tasks that died are run
    again). The back-end's iterator is closed on the way out (an interrupt: it cancels its work).

    ``database`` (``Store.identity``) and ``config`` make the log's header: resuming a log made with other
    settings or another database raises InLocError before any query runs."""
    log_path = default_log_path(results_path, log_path)
    for q in queries:
        encode_name(q.name)  # a name the results file cannot hold stops the batch now, not after it
    check_outputs(results_path, log_path)
    header = make_header(config.to_dict(), database)
    with RunLog(log_path, header) if log_path is not None else contextlib.nullcontext() as log:
        done = dict(log.done) if log is not None else {}
        sha = {q.name: query_sha256(q) for q in queries} if log is not None else {}
        todo = [q for q in queries if q.name not in done or _changed(done[q.name], sha.get(q.name))]
        bar = tqdm(total=len(todo), desc="localize", disable=not progress)
        results = backend(todo)
        try:
            for r in results:
                r.query_sha256 = sha.get(r.query)
                done[r.query] = r
                if log is not None:
                    log.write(r)
                bar.update(1)
        finally:
            bar.close()
            close = getattr(results, "close", None)
            if close is not None:
                close()
        out = [done[q.name] for q in queries]
        if results_path is not None:
            write_results(results_path, {r.query: r.pose for r in out if r.localized})
            config.save(Path(results_path).with_suffix(".config.json"))
    return out


def _changed(record: LocalizationResult, sha: str | None) -> bool:
    """The query's image is not the one its record was computed from (a record without a hash: an older
    log, taken as it is)."""
    return record.query_sha256 is not None and record.query_sha256 != sha


def localize_batch(
    localizer: "Localizer",
    queries: Sequence[Query],
    results_path: str | Path | None = None,
    log_path: str | Path | None = None,
    progress: bool = True,
    workers: int = 1,
) -> list[LocalizationResult]:
    """``run_batch`` with ``local_backend(localizer, workers)``: ``workers`` > 1 runs that many streams on
    ``num_threads=1``, this process and ``workers - 1`` local processes with their own Localizer (results
    identical to one process; the log is in completion order)."""
    localizer.store.check_shards()  # a damaged store stops the batch before its first query
    return run_batch(
        queries,
        local_backend(localizer, workers),
        localizer.config,
        results_path,
        log_path,
        progress,
        database=localizer.store.identity(),
    )


def local_backend(localizer: "Localizer", workers: int = 1) -> Backend:
    """Results as they finish: here, or on ``workers`` streams: this process (a thread on the Localizer's
    caches with ``num_threads=1``: it starts at once, while the others start up) and ``workers - 1`` local
    processes. Each stream takes the next query when it is free."""

    def run(queries: Sequence[Query]) -> Iterator[LocalizationResult]:
        if workers <= 1 or len(queries) <= 1:
            yield from (localizer.localize(q) for q in queries)
            return
        yield from _streams(localizer, queries, workers)

    return run


def _streams(localizer: "Localizer", queries: Sequence[Query], workers: int) -> Iterator[LocalizationResult]:
    cfg = localizer.config.replace(num_threads=1)
    todo, lock = iter(queries), threading.Lock()
    done: queue_mod.Queue = queue_mod.Queue()
    stop = threading.Event()

    def take() -> Query | None:
        with lock:
            return None if stop.is_set() else next(todo, None)

    def local() -> None:  # this process's stream
        loc = localizer.with_threads(1)  # the Localizer's caches, warm when it has localized before
        while (q := take()) is not None:
            done.put(loc.localize(q))
        done.put(None)

    def remote(f, q: Query) -> None:  # a worker's query finished: its result, then its next query
        try:
            r = LocalizationResult.from_json(f.result())
        except Exception as e:  # a lost worker process: that query fails (re-run on resume)
            r = LocalizationResult(
                q.name, "failed", reason=f"worker process failed: {type(e).__name__}: {e}", evidence={TASK_FAILED: True}
            )
        done.put(r)
        submit()

    def submit() -> None:
        q = take()
        if q is None:
            done.put(None)
            return
        try:
            pool.submit(_worker_localize, q).add_done_callback(lambda f, q=q: remote(f, q))
        except RuntimeError as e:  # the pool is broken or shut down: this query fails, the stream ends
            done.put(
                LocalizationResult(q.name, "failed", reason=f"worker pool failed: {e}", evidence={TASK_FAILED: True})
            )
            done.put(None)

    n_proc = min(workers, len(queries)) - 1
    init = (type(localizer), str(localizer.store.root), cfg, localizer.dataset)
    with ProcessPoolExecutor(
        n_proc, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker, initargs=init
    ) as pool:
        here = threading.Thread(target=local, daemon=True)
        try:
            streams = 2 * n_proc  # two queries queued per process: it never waits for the next one
            for _ in range(streams):
                submit()
            here.start()
            streams += 1
            while streams:
                r = done.get()
                if r is None:
                    streams -= 1
                else:
                    yield r
        except BaseException:  # an interrupt (SIGINT, SIGTERM via the cli) or the consumer stopping early
            stop.set()
            _end_workers(pool)  # their queries are not waited for: every record that finished is written
            raise
        finally:  # no new query starts
            stop.set()
        here.join()


def _end_workers(pool: ProcessPoolExecutor) -> None:
    """Stop the pool's worker processes now (terminate, then kill what is left), and the pool with them."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(5)
            if p.is_alive():
                p.kill()
                p.join(5)


_WORKER: dict[str, "Localizer"] = {}


def _init_worker(localizer_type: type, db_dir: str, config: Config, dataset: Dataset) -> None:
    """Process-pool initializer: this worker's Localizer (library thread pools pinned by it); the worker ends
    itself when its parent is gone (killed with SIGKILL: nothing else would stop it)."""
    _watch_parent()
    _WORKER["loc"] = localizer_type(db_dir, config, dataset=dataset)


def _watch_parent(period: float = 1.0) -> None:
    import os
    import time

    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(1)  # orphaned: reparented to init

    threading.Thread(target=watch, daemon=True, name="inloc-parent-watch").start()


def _worker_localize(query: Query) -> dict:
    return _WORKER["loc"].localize(query).to_json()


def queries_from_images(paths: Sequence[Path], camera_for) -> list[Query]:
    """Queries from plain image files; ``camera_for(path) -> Camera`` gives each one's intrinsics."""
    return [Query(p.name, p, camera_for(p)) for p in paths]
