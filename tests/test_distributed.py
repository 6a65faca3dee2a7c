"""dask.distributed execution gives the single-process results (LocalCluster of 2 workers)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

pytest.importorskip("dask.distributed")

from inloc import build_database  # noqa: E402
from inloc.config import get_config  # noqa: E402
from inloc.datasets.inloc_layout import read_inloc_layout  # noqa: E402
from inloc.datasets.model import Dataset, Query  # noqa: E402
from inloc.distributed import build_database_distributed, client_for, localize_distributed  # noqa: E402
from inloc.geometry import pose_error  # noqa: E402

pytestmark = pytest.mark.slow  # dask clusters and worker processes: end-to-end runs of minutes


def test_distributed_build_and_localize_match_single_process(tiny_building, tiny_db, tiny_results, tmp_path):
    ds = read_inloc_layout(tiny_building)
    sub = Dataset("sub", ds.database[:24], [], ds.scans)  # a subset keeps the test short
    cfg = get_config().replace(**{"retrieval.densevlad.vocab_size": 16})
    single = build_database(sub, cfg, tmp_path / "single", shard_size=8, progress=False)
    queries = [Query(q.name, q.image_path, q.camera) for q in ds.queries[:3]]
    with client_for(workers=2) as client:
        dist = build_database_distributed(sub, cfg, tmp_path / "dist", client, shard_size=8, progress=False)
        res = localize_distributed(tiny_db, queries, client, results_path=tmp_path / "res.txt", progress=False)
    assert dist.is_complete
    with h5py.File(dist.global_path) as fa, h5py.File(single.global_path) as fb:
        assert np.allclose(fa["global"][()], fb["global"][()], atol=1e-6)
    for i in range(3):
        assert dist.read_shard_globals(i)[0] == single.read_shard_globals(i)[0]
    assert [r.query for r in res] == [q.name for q in queries]
    for a, b in zip(res, tiny_results[:3]):
        assert a.status == b.status, (a.query, a.reason, b.reason)
        if a.pose is not None and b.pose is not None:
            dp, dr = pose_error(a.pose, b.pose)
            assert dp < 0.02 and dr < 0.5  # RANSAC may draw differently in another process
    assert (tmp_path / "res.log.jsonl").is_file() and (tmp_path / "res.txt").is_file()


# ---------------------------------------------------------------------------------- faults and resume
def _when_logged(log_path, n, action, timeout=300.0):
    """Run ``action()`` on a thread as soon as the log holds ``n`` records (after its header line; or give up after
    ``timeout``)."""
    import threading
    import time

    def watch():
        t0 = time.time()
        while time.time() - t0 < timeout:
            if log_path.is_file() and log_path.read_text().count("\n") >= n + 1:
                action()
                return
            time.sleep(0.05)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    return th


def _kill_a_busy_worker(client):
    import os
    import signal
    import time

    for _ in range(200):  # wait until some worker is running a task, then kill its process
        busy = [w for w, keys in client.processing().items() if keys]
        if busy:
            pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
            os.kill(pid, signal.SIGKILL)
            return True
        time.sleep(0.05)
    return False


def _same_results(res, ref):
    assert [r.query for r in res] == [r.query for r in ref]
    for a, b in zip(res, ref):
        assert a.status == b.status, (a.query, a.reason, b.reason)
        if a.pose is not None and b.pose is not None:
            dp, dr = pose_error(a.pose, b.pose)
            assert dp < 0.02 and dr < 0.5


def test_distributed_localize_survives_a_lost_worker_and_an_interrupt(tiny_building, tiny_db, tiny_results, tmp_path):
    import _thread

    import dask

    from inloc import read_log
    from inloc.runlog import TASK_FAILED

    ds = read_inloc_layout(tiny_building)
    queries = [Query(q.name, q.image_path, q.camera) for q in ds.queries[:4]]
    ref = tiny_results[:4]
    # allowed-failures 0: a task whose worker dies is not rescheduled (KilledWorker) -> a 'failed' record
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), client_for(workers=2) as client:
        out = tmp_path / "killed.txt"
        log = out.with_suffix(".log.jsonl")
        _when_logged(log, 1, lambda: _kill_a_busy_worker(client))
        res = localize_distributed(tiny_db, queries, client, results_path=out, progress=False)
        lost = [r for r in res if TASK_FAILED in r.evidence]
        assert lost and all(r.status == "failed" and "KilledWorker" in r.reason for r in lost)
        assert len(read_log(log)) == len(queries)  # every query has its record, the lost ones too
        again = localize_distributed(tiny_db, queries, client, results_path=out, progress=False)
        _same_results(again, ref)  # resumed: the lost queries ran again, the others were read from the log
        assert len(read_log(log)) == len(queries) + len(lost)

        out2 = tmp_path / "interrupted.txt"
        log2 = out2.with_suffix(".log.jsonl")
        _when_logged(log2, 1, _thread.interrupt_main)
        with pytest.raises(KeyboardInterrupt):
            localize_distributed(tiny_db, queries, client, results_path=out2, progress=False)
        n_done = len(read_log(log2))
        assert 1 <= n_done < len(queries) and not out2.exists()
        resumed = localize_distributed(tiny_db, queries, client, results_path=out2, progress=False)
        _same_results(resumed, ref)
        assert len(read_log(log2)) == len(queries)  # nothing finished before the interrupt ran twice


def test_distributed_build_recomputes_a_lost_shard_and_resumes_after_an_interrupt(tiny_building, tmp_path):
    import dask

    from inloc import build_database

    ds = read_inloc_layout(tiny_building)
    sub = Dataset("sub", ds.database[:24], [], ds.scans)
    cfg = get_config().replace(**{"retrieval.densevlad.vocab_size": 16, "pv.enabled": False})
    single = build_database(sub, cfg, tmp_path / "single", shard_size=4, progress=False)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), client_for(workers=2) as client:
        import threading

        killed = []

        def kill_when_first_shard_is_written():
            import time

            for _ in range(6000):
                if any((tmp_path / "dist" / "features").glob("shard_*.h5")):
                    killed.append(_kill_a_busy_worker(client))
                    return
                time.sleep(0.05)

        th = threading.Thread(target=kill_when_first_shard_is_written, daemon=True)
        th.start()
        dist = build_database_distributed(sub, cfg, tmp_path / "dist", client, shard_size=4, progress=False)
        th.join(5)
        assert killed == [True]  # a worker died with a shard on it, and the build still completed

        import _thread

        def interrupt_when_first_shard_is_written():
            import time

            for _ in range(6000):
                if any((tmp_path / "dist2" / "features").glob("shard_*.h5")):
                    _thread.interrupt_main()
                    return
                time.sleep(0.05)

        threading.Thread(target=interrupt_when_first_shard_is_written, daemon=True).start()
        with pytest.raises(KeyboardInterrupt):
            build_database_distributed(sub, cfg, tmp_path / "dist2", client, shard_size=4, progress=False)
        assert not (tmp_path / "dist2" / "COMPLETE").exists()
        assert not list((tmp_path / "dist2").rglob("*.tmp"))  # only whole files were left
        dist2 = build_database_distributed(sub, cfg, tmp_path / "dist2", client, shard_size=4, progress=False)
    assert dist.is_complete and dist2.is_complete
    with h5py.File(dist2.global_path) as fa, h5py.File(single.global_path) as fb:
        assert np.allclose(fa["global"][()], fb["global"][()], atol=1e-6)
    with h5py.File(dist.global_path) as fa, h5py.File(single.global_path) as fb:
        assert np.allclose(fa["global"][()], fb["global"][()], atol=1e-6)
    for i in range(6):
        assert dist.read_shard_globals(i)[0] == single.read_shard_globals(i)[0]
