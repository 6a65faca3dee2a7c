"""Notice a database store changed under the running server (issue 26).

The service loads the store once; a shard truncated, rewritten or replaced while it runs would make later
answers come from a damaged or different database (and, through memory maps, killed the process with
SIGBUS). ``StoreWatch`` records every store file's (size, mtime, inode) at start and compares them before
and after each job (on the worker thread; ~1 us a file). The first difference is kept: from then on the
service answers 503 with it ("restart inloc serve"), ``/health`` reports it, and the process stays up.
Reads themselves are checked too (``Store(mapped=False)``), for a change between two comparisons.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

from ..errors import InLocError


class StoreChanged(InLocError):
    """The store's files are not the ones the server loaded."""


def _stat(p: Path) -> tuple[int, int, int] | None:
    try:
        st = os.stat(p)
    except OSError:
        return None
    return st.st_size, st.st_mtime_ns, st.st_ino


class StoreWatch:
    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.files = {
            p: _stat(p) for p in sorted(self.root.rglob("*")) if p.is_file() and not p.name.startswith(".")
        }  # dot files: a build's temporaries
        self.problem: str | None = None
        self._lock = threading.Lock()

    def _first_change(self) -> str | None:
        for p, was in self.files.items():
            now = _stat(p)
            if now == was:
                continue
            rel = p.relative_to(self.root)
            if now is None:
                return f"{rel} was removed"
            if now[2] != was[2]:
                return f"{rel} was replaced (another file now)"
            if now[0] != was[0]:
                return f"{rel} changed size ({was[0]} -> {now[0]} bytes)"
            return f"{rel} was rewritten (modification time changed)"
        return None

    def check(self) -> None:
        """Raise StoreChanged when a store file differs from the start (once seen, always)."""
        with self._lock:
            if self.problem is None:
                change = self._first_change()
                if change is not None:
                    self.problem = (
                        f"the database changed on disk while the server runs ({change}); answers "
                        "would come from a damaged or different store: restart `inloc serve` "
                        "(after any `inloc build` has finished)"
                    )
            problem = self.problem
        if problem is not None:
            raise StoreChanged(problem)
