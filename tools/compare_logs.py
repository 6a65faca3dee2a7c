"""Bit-for-bit comparison of two localization logs (JSON lines, ``LocalizationResult.to_json``).

    python benchmarks/compare_logs.py OLD.log.jsonl NEW.log.jsonl [--issue17]

Every field of every OLD record must be equal (exactly: floats as written, i.e. repr round trip) in the NEW
record of the same query; ``timings`` are skipped, and fields only NEW has are listed (additions, not changes).
``--issue17``: compare the decision's ``agreeing`` views as a set and the lone-pose ``reason`` by its kind
(issue 17 lists the answer's view first and words that reason differently; the decision is the same).
Used for issue 16's "same outputs, bit for bit" check of the staged pipeline (RESULTS.md "Query cost").
"""
from __future__ import annotations

import argparse
import json


def records(path: str) -> dict[str, dict]:
    return {r["query"]: r for r in map(json.loads, open(path))}


def diff(a, b, path: str = "") -> list[str]:
    """Paths where ``b`` differs from ``a`` (keys only ``b`` has are ignored)."""
    if isinstance(a, dict):
        if not isinstance(b, dict):
            return [path]
        return [d for k in a if k != "timings"
                for d in ([f"{path}/{k} (missing)"] if k not in b else diff(a[k], b[k], f"{path}/{k}"))]
    if isinstance(a, list):
        if not isinstance(b, list) or len(a) != len(b):
            return [f"{path} (length)"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in diff(x, y, f"{path}[{i}]")]
    return [] if a == b or (a != a and b != b) else [path]


def issue17_view(r: dict) -> dict:
    r = json.loads(json.dumps(r))
    ev = r.get("evidence") or {}
    if "agreeing" in ev:
        ev["agreeing"] = sorted(ev["agreeing"])
    if (r.get("reason") or "").startswith("lone pose:"):
        r["reason"] = "lone pose"
    return r


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("old")
    p.add_argument("new")
    p.add_argument("--issue17", action="store_true")
    a = p.parse_args()
    old, new = records(a.old), records(a.new)
    view = issue17_view if a.issue17 else (lambda r: r)
    same, extra = 0, set()
    for q, o in old.items():
        if q not in new:
            print(f"{q}: missing in {a.new}")
            continue
        n = new[q]
        extra |= set(n) - set(o)
        for co, cn in zip(o.get("candidates", []), n.get("candidates", [])):
            extra |= {"candidates/" + k for k in set(cn) - set(co)}
        d = diff(view(o), view(n))
        if d:
            print(f"{q}: {o['status']} -> {n['status']}, {len(d)} fields differ: {', '.join(d[:6])}")
        else:
            same += 1
    print(f"{same}/{len(old)} records identical in every field of the old log (timings excluded); "
          f"fields only in the new log: {sorted(extra) or 'none'}")


if __name__ == "__main__":
    main()
