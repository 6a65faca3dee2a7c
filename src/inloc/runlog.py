"""The JSON-lines run log of a localization batch: one ``LocalizationResult.to_json()`` per line, appended
and flushed as each query finishes, read back to resume. Written by ``inloc.batch.run_batch`` whichever
back-end computes the results (one process, local workers, dask).

A log has one writer at a time: ``RunLog`` holds an exclusive ``fcntl.flock`` on it while open, and a second
run writing the same log stops with an ``InLocError`` instead of interleaving lines. A last line cut short by
a killed process is dropped on open (that query runs again).

Provenance: the first line of a log is its header, ``{"inloc_log": 1, "settings": ..., "database": ...}``:
the effective config (the answers' settings; ``--floor`` is ``retrieval.restrict_to_floor``) and the identity
of the database (``Store.identity``). A run resuming the log with other settings or another database is
refused (``RunLog(header=...)``: InLocError naming what differs), so the log and ``R.config.json`` always
describe the same answers. A log written before headers (no first header line) is resumed unchecked, with a
warning. Each record carries the sha256 of its query's image file (``query_sha256``): a query whose image
changed is run again, its new record superseding the old one (``latest``).

Records that are not a verdict on the query are run again on resume: a task that died (``TASK_FAILED``: a lost
worker process or dask task) and a failure of the store or the environment (``RETRY``: an unreadable store
file, a numba or memory error; ``inloc.localizer.Localizer.localize`` classifies).
"""

from __future__ import annotations

import fcntl
import json
import os
import warnings
from pathlib import Path

from .errors import InLocError
from .results import LocalizationResult

# evidence key of a record whose task died (``inloc.distributed``: lost worker, task error): not a verdict on
# the query, so a resumed run (single-process or distributed) runs that query again
TASK_FAILED = "distributed_task_failed"
# evidence key of a failure that is not the query's own (store, environment): run again on resume
RETRY = "retry"
HEADER_KEY = "inloc_log"
# config keys that never change an answer: a resumed run may differ in them
UNCHECKED = ("name", "num_threads", "pin_library_threads", "serve", "evaluation")


def is_final(r: LocalizationResult) -> bool:
    """False for a record a resumed run computes again (its task died, or the store / environment failed)."""
    return TASK_FAILED not in r.evidence and not r.evidence.get(RETRY)


def make_header(settings: dict, database: dict | None) -> dict:
    """The log's first line: the settings the answers are computed with and the database's identity."""
    return json.loads(json.dumps({HEADER_KEY: 1, "settings": settings, "database": database}))  # tuples: lists


def _flat(d: object, prefix: str = "") -> dict:
    if not isinstance(d, dict):
        return {prefix: d}
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def header_differences(old: dict, new: dict) -> list[str]:
    """What differs between two headers, one 'KEY: log X, now Y' each (``UNCHECKED`` config keys ignored)."""
    out = []
    if old.get("database") != new.get("database"):
        a, b = old.get("database") or {}, new.get("database") or {}
        out.append(
            f"the database (log: {a.get('path')} sha256 {str(a.get('sha256'))[:12]}, now: {b.get('path')} "
            f"sha256 {str(b.get('sha256'))[:12]}: another or a rebuilt database)"
        )
    fa, fb = _flat(old.get("settings") or {}), _flat(new.get("settings") or {})
    for k in sorted(set(fa) | set(fb)):
        if k.split(".")[0] in UNCHECKED or fa.get(k) == fb.get(k):
            continue
        what = "--floor (retrieval.restrict_to_floor)" if k == "retrieval.restrict_to_floor" else k
        out.append(f"{what}: log {fa.get(k, '(absent)')!r}, now {fb.get(k, '(absent)')!r}")
    return out


def latest(records: list[LocalizationResult]) -> list[LocalizationResult]:
    """One record per query, the last one written (a re-run supersedes), in order of first appearance."""
    out: dict[str, LocalizationResult] = {}
    for r in records:
        out[r.query] = r
    return list(out.values())


def parse_log(text: str, path: Path, allow_partial_last: bool = False) -> list[LocalizationResult]:
    """LocalizationResults of a log's text; a corrupt line raises InLocError naming its number."""
    lines = text.split("\n")
    out = []
    for ln, line in enumerate(lines, 1):
        if not line.strip() or (ln == 1 and _is_header(line)):
            continue
        try:
            out.append(LocalizationResult.from_json(json.loads(line)))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError, InLocError) as e:
            if allow_partial_last and ln == len(lines):
                break  # no newline after it: a write cut short
            raise InLocError(f"line {ln}: not a localization record ({type(e).__name__}: {e})", path) from None
    return out


def _is_header(line: str) -> bool:
    try:
        d = json.loads(line)
    except json.JSONDecodeError:
        return False
    return isinstance(d, dict) and HEADER_KEY in d


def _header_of(text: str) -> dict | None:
    first = text.split("\n", 1)[0]
    return json.loads(first) if first.strip() and _is_header(first) else None


def read_log(path: str | Path, superseded: bool = True) -> list[LocalizationResult]:
    """Every record of a log, in file order (a last line cut short by a kill is ignored; the header is not a
    record); ``superseded=False``: only each query's last record (``latest``)."""
    p = Path(path)
    if not p.is_file():
        raise InLocError("log file not found", p)
    recs = parse_log(p.read_text(), p, allow_partial_last=True)
    return recs if superseded else latest(recs)


def read_log_header(path: str | Path) -> dict | None:
    """The log's header (settings, database), or None for a log written before headers."""
    p = Path(path)
    if not p.is_file():
        raise InLocError("log file not found", p)
    return _header_of(p.read_text())


class RunLog:
    """An open, exclusively locked log: ``done`` (what an earlier run finished, by query name, the last record
    of each; records that are not final, ``is_final``, are left out so they run again), ``write`` (append one).

    ``header`` (``make_header``): written first into a new log; a log with another header is refused
    (InLocError naming the differences); a log without one (older inloc) is resumed with a warning."""

    def __init__(self, path: str | Path, header: dict | None = None) -> None:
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
        old = _header_of(text)
        if header is not None:
            if old is not None:
                diff = header_differences(old, header)
                if diff:
                    self._fh.close()
                    raise InLocError(
                        "this log was made with other settings: " + "; ".join(diff) + f". Delete "
                        f"{self.path.name} (and re-run every query) or use another --out",
                        self.path,
                    )
            elif text.strip():
                warnings.warn(
                    f"{self.path}: a log written by an older inloc (no settings header): resuming it "
                    "without checking that its answers were made with these settings",
                    stacklevel=3,
                )
        self.header = old
        records = parse_log(text, self.path)
        self.done = {r.query: r for r in latest(records) if is_final(r)}
        self._fh.seek(0, os.SEEK_END)
        if header is not None and not text.strip():
            self._fh.write(json.dumps(header) + "\n")
            self._fh.flush()
            self.header = header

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
