"""The ``inloc`` command line: thin wrappers, each a call into the Python API.

Each subcommand is registered by a ``_cmd_<name>(sub)`` function below that adds its parser and sets
``func``; keep the work in the library, not here.
"""
from __future__ import annotations

import argparse
import sys

from .errors import InLocError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="inloc", description="Indoor visual localization (InLoc) toolbox.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, fn in sorted(globals().items()):
        if name.startswith("_cmd_") and callable(fn):
            fn(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InLocError as e:
        print(f"inloc: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
