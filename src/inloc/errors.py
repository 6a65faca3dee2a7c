"""The one exception type users catch."""
from __future__ import annotations


class InLocError(Exception):
    """Bad input or an unrecoverable condition; the message names the file and the problem."""

    def __init__(self, message: str, path: object | None = None) -> None:
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)
