"""hloc interop: its retrieval pairs file (``query_name db_name`` per line), written from a run's shortlists.

The query intrinsics file (``queries_with_intrinsics.txt``) is read by ``inloc.datasets.queries``
(``hloc_intrinsics``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from ..datasets.imageio import write_text
from ..errors import InLocError


def pairs_lines(results: Iterable) -> list[str]:
    """``query db`` for every shortlisted database image of every result, best first (hloc's pairs format).
    Names with whitespace cannot be written in it: InLocError naming the first one."""
    lines = []
    for r in results:
        for db_name, _score in r.shortlist:
            for n in (r.query, db_name):
                if not n or any(c.isspace() for c in n):
                    raise InLocError(f"name {n!r} has whitespace: it cannot be written in an hloc pairs file")
            lines.append(f"{r.query} {db_name}")
    return lines


def write_pairs(path: str | Path, results: Iterable) -> Path:
    """Write the hloc pairs file of ``results`` (their retrieval shortlists) atomically; returns its path."""
    lines = pairs_lines(results)
    write_text(path, "".join(ln + "\n" for ln in lines))
    return Path(path)
