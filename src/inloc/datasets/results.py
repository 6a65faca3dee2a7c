"""Results / submission files: one line per query ``name qw qx qy qz tx ty tz`` (world -> camera)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InLocError
from ..geometry import Pose
from .imageio import write_text


def format_pose_line(name: str, pose: Pose) -> str:
    if any(c.isspace() for c in name):
        raise InLocError(f"query name {name!r} contains whitespace: not representable in a results file")
    q, t = pose.quaternion, pose.t
    return f"{name} " + " ".join(f"{v:.17g}" for v in (*q, *t))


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
        if parts[0] in out:
            raise InLocError(f"line {ln}: duplicate name {parts[0]}", path)
        try:
            out[parts[0]] = Pose.from_qt(vals[:4], vals[4:])
        except InLocError as e:
            raise InLocError(f"line {ln}: {e}", path) from None
    return out
