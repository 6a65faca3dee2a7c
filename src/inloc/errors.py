"""The one exception type users catch."""

from __future__ import annotations

import warnings
from pathlib import Path


class InLocError(Exception):
    """Bad input or an unrecoverable condition; the message names the file and the problem."""

    def __init__(self, message: str, path: object | None = None) -> None:
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


def report_bad(bad: list[InLocError], skip: bool, root: Path) -> None:
    """Every bad input of a dataset at once: one InLocError listing them all, or (``skip``) a warning each."""
    if not bad:
        return
    if skip:
        for e in bad:
            warnings.warn(f"skipped: {e}", stacklevel=3)
        return
    raise InLocError(
        f"{len(bad)} bad input(s), fix them or pass --skip-bad (skip_bad=True) to leave them out:\n  "
        + "\n  ".join(str(e) for e in bad),
        root,
    )
