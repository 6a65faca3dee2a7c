"""Results / submission files: one line per query ``name qw qx qy qz tx ty tz`` (world -> camera).

Names are written escaped (``encode_name``): each whitespace or non-printable character, each ``%`` and a
leading ``#`` becomes ``%XX`` per UTF-8 byte (``mein foto.jpg`` -> ``mein%20foto.jpg``, ``100%.jpg`` ->
``100%25.jpg``); ``read_results`` maps them back (``decode_name``), so every name a file system can hold
round-trips. A name without those characters is written as it is.
"""

from __future__ import annotations

from pathlib import Path
from urllib.parse import unquote

import numpy as np

from ..errors import InLocError
from ..geometry import Pose
from .imageio import write_text


def _needs_escape(c: str, first: bool) -> bool:
    return c.isspace() or c == "%" or not c.isprintable() or (first and c == "#")


def encode_name(name: str) -> str:
    """``name`` as written in a results file: one field, reversible (``decode_name``). InLocError for a name no
    file can hold (empty)."""
    if not name:
        raise InLocError("empty query name: not representable in a results file")
    if not any(_needs_escape(c, i == 0) for i, c in enumerate(name)):
        return name
    out = []
    for i, c in enumerate(name):
        if _needs_escape(c, i == 0):
            out.append("".join(f"%{b:02X}" for b in c.encode("utf-8", "surrogateescape")))
        else:
            out.append(c)
    return "".join(out)


def decode_name(field: str) -> str:
    """The name of a results file's first field (``%XX`` decoded; a ``%`` not followed by two hex digits is
    kept as it is)."""
    return unquote(field, errors="surrogateescape") if "%" in field else field


def format_pose_line(name: str, pose: Pose) -> str:
    q, t = pose.quaternion, pose.t
    return f"{encode_name(name)} " + " ".join(f"{v:.17g}" for v in (*q, *t))


def write_results(path: str | Path, poses: dict[str, Pose]) -> None:
    """Atomic write; names keep insertion order."""
    write_text(path, "".join(format_pose_line(n, p) + "\n" for n, p in poses.items()))


def read_results(path: str | Path) -> dict[str, Pose]:
    path = Path(path)
    if not path.is_file():
        raise InLocError("results file not found", path)
    out: dict[str, Pose] = {}
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise InLocError(f"line {ln}: expected 'name qw qx qy qz tx ty tz', got {len(parts)} fields", path)
        try:
            vals = np.array([float(v) for v in parts[1:]])
        except ValueError:
            raise InLocError(f"line {ln}: non-numeric value", path) from None
        if not np.all(np.isfinite(vals)):
            raise InLocError(f"line {ln}: NaN or inf in pose", path)
        name = decode_name(parts[0])
        if name in out:
            raise InLocError(f"line {ln}: duplicate name {name}", path)
        try:
            out[name] = Pose.from_qt(vals[:4], vals[4:])
        except InLocError as e:
            raise InLocError(f"line {ln}: {e}", path) from None
    return out
