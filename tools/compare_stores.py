"""Bit-for-bit comparison of two database stores (every HDF5 dataset and attribute, every other file).

    python tools/compare_stores.py OLD_DB NEW_DB

Prints one line per difference and a summary; exits 1 on any difference. Timestamps (the COMPLETE marker)
are not compared.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import h5py
import numpy as np

SKIP = {"COMPLETE"}


def _h5_items(path: Path) -> dict[str, object]:
    out: dict[str, object] = {}
    with h5py.File(path, "r") as f:

        def visit(name: str, obj) -> None:
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()]
            for k, v in obj.attrs.items():
                out[f"{name}@{k}"] = v

        f.visititems(visit)
        for k, v in f.attrs.items():
            out[f"@{k}"] = v
    return out


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind in "fc":
        return bool(np.array_equal(a, b, equal_nan=True))
    return bool(np.array_equal(a, b))


def compare(old: Path, new: Path) -> list[str]:
    """Differences between two store folders (relative paths, with the dataset inside an HDF5 file)."""
    files = lambda root: {p.relative_to(root) for p in root.rglob("*") if p.is_file() and p.name not in SKIP}  # noqa: E731
    a, b = files(old), files(new)
    diffs = [f"only in {old}: {p}" for p in sorted(a - b)] + [f"only in {new}: {p}" for p in sorted(b - a)]
    n = 0
    for rel in sorted(a & b):
        pa, pb = old / rel, new / rel
        if rel.suffix == ".h5":
            da, db = _h5_items(pa), _h5_items(pb)
            diffs += [f"{rel}:{k} (missing in one)" for k in sorted(set(da) ^ set(db))]
            diffs += [f"{rel}:{k}" for k in sorted(set(da) & set(db)) if not _same(da[k], db[k])]
            n += len(da)
        elif pa.read_bytes() != pb.read_bytes():
            diffs.append(f"{rel} (bytes differ)")
        n += 1
    print(f"{len(a & b)} files, {n} items compared; {len(diffs)} differences")
    return diffs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("old", type=Path)
    p.add_argument("new", type=Path)
    a = p.parse_args()
    diffs = compare(a.old, a.new)
    for d in diffs:
        print(d)
    sys.exit(1 if diffs else 0)


if __name__ == "__main__":
    main()
