"""The JSON-lines run log of a localization batch: one ``LocalizationResult.to_json()`` per line, appended
and flushed as each query finishes, read back to resume. Written by ``inloc.batch.run_batch`` whichever
back-end computes the results (one process, local workers, dask).

A log has one writer at a time: ``RunLog`` holds an exclusive ``fcntl.flock`` on it while open, and a second
run writing the same log stops with an ``InLocError`` instead of interleaving lines. A last line cut short by
a killed process is dropped on open (that query runs again).
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

from .errors import InLocError
from .results import LocalizationResult

# evidence key of a record whose task died (``inloc.distributed``: lost worker, task error): not a verdict on
# the query, so a resumed run (single-process or distributed) runs that query again
TASK_FAILED = "distributed_task_failed"


def parse_log(text: str, path: Path, allow_partial_last: bool = False) -> list[LocalizationResult]:
    """LocalizationResults of a log's text; a corrupt line raises InLocError naming its number."""
    lines = text.split("\n")
    out = []
    for ln, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            out.append(LocalizationResult.from_json(json.loads(line)))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError, InLocError) as e:
            if allow_partial_last and ln == len(lines):
                break  # no newline after it: a write cut short
            raise InLocError(f"line {ln}: not a localization record ({type(e).__name__}: {e})", path) from None
    return out


def read_log(path: str | Path) -> list[LocalizationResult]:
    """Every record of a log, in file order (a last line cut short by a kill is ignored)."""
    p = Path(path)
    if not p.is_file():
        raise InLocError("log file not found", p)
    return parse_log(p.read_text(), p, allow_partial_last=True)


class RunLog:
    """An open, exclusively locked log: ``done`` (what an earlier run finished, by query name; records of
    tasks that died are left out so they run again), ``write`` (append one)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a+")
        try:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._fh.close()
            raise InLocError(
                "another run is writing this log right now (it holds its lock); wait for it, or write to another --out",
                self.path,
            ) from None
        self._fh.seek(0)
        text = self._fh.read()
        if text and not text.endswith("\n"):  # cut short by a kill: drop the partial record
            keep = text.rfind("\n") + 1
            self._fh.truncate(keep)
            text = text[:keep]
        self.done = {r.query: r for r in parse_log(text, self.path) if TASK_FAILED not in r.evidence}
        self._fh.seek(0, os.SEEK_END)

    def write(self, result: LocalizationResult) -> None:
        self._fh.write(json.dumps(result.to_json()) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())  # on disk as soon as the query is done

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()  # releases the lock

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
