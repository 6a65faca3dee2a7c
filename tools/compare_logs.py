"""Do two localization logs hold the same outputs? Bit-for-bit comparison of JSON-lines logs
(``LocalizationResult.to_json``, the ``.log.jsonl`` beside an ``inloc localize --out`` file).

    python tools/compare_logs.py OLD.log.jsonl NEW.log.jsonl [--show 6]

Every field of every OLD record must be equal (exactly: floats as written, i.e. repr round trip) in the NEW
record of the same query; ``timings`` are skipped. Fields only NEW has are listed (additions, not changes).
A query in only one of the logs is a difference. Prints one line per differing query and a summary line
(``40/40 records identical``); exits 0 when every record is identical, 1 otherwise (2: unreadable input).
Used by tools/refactor_check.sh.
"""

from __future__ import annotations

import argparse
import json
import sys


def records(path: str) -> dict[str, dict]:
    """Each query's last record (a log's header line, ``{"inloc_log": ...}``, is not a record); poses in the
    layout before issue 27 (``{"q", "t"}``) are read as ``{"q_wxyz", "t"}``."""
    with open(path) as f:
        rows = [_pose_layout(json.loads(line)) for line in f if line.strip()]
    return {r["query"]: r for r in rows if "query" in r}


def _pose_layout(o):
    if isinstance(o, dict):
        if set(o) == {"q", "t"}:
            return {"q_wxyz": o["q"], "t": o["t"]}
        return {k: _pose_layout(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_pose_layout(v) for v in o]
    return o


def diff(a, b, path: str = "") -> list[str]:
    """Paths where ``b`` differs from ``a`` (keys only ``b`` has are ignored; so are ``timings``)."""
    if isinstance(a, dict):
        if not isinstance(b, dict):
            return [path]
        return [
            d
            for k in a
            if k != "timings"
            for d in ([f"{path}/{k} (missing)"] if k not in b else diff(a[k], b[k], f"{path}/{k}"))
        ]
    if isinstance(a, list):
        if not isinstance(b, list) or len(a) != len(b):
            return [f"{path} (length)"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in diff(x, y, f"{path}[{i}]")]
    return [] if a == b or (a != a and b != b) else [path]  # NaN == NaN here


def compare(old: dict[str, dict], new: dict[str, dict], show: int = 6) -> tuple[int, int, list[str], set[str]]:
    """(identical records, records compared in all, one line per difference, fields only the new log has)."""
    same, lines, extra = 0, [], set()
    for q, o in old.items():
        if q not in new:
            lines.append(f"{q}: only in the old log")
            continue
        n = new[q]
        extra |= set(n) - set(o)
        for co, cn in zip(o.get("candidates") or [], n.get("candidates") or []):
            extra |= {"candidates/" + k for k in set(cn) - set(co)}
        d = diff(o, n)
        if d:
            lines.append(f"{q}: {o.get('status')} -> {n.get('status')}, {len(d)} fields differ: {', '.join(d[:show])}")
        else:
            same += 1
    only_new = [q for q in new if q not in old]
    lines += [f"{q}: only in the new log" for q in only_new]
    return same, len(old) + len(only_new), lines, extra


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("old")
    p.add_argument("new")
    p.add_argument("--show", type=int, default=6, help="differing field paths printed per query")
    a = p.parse_args()
    try:
        old, new = records(a.old), records(a.new)
    except (OSError, ValueError, KeyError) as e:
        print(f"cannot read the logs: {e}", file=sys.stderr)
        return 2
    same, total, lines, extra = compare(old, new, a.show)
    for line in lines:
        print(line)
    print(
        f"{same}/{total} records identical (every field of the old log, timings excluded); "
        f"fields only in the new log: {sorted(extra) or 'none'}"
    )
    return 0 if same == total and total > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
