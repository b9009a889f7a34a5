"""`dynshield manifest FOLDER...`: write (or with --check, verify) each policy folder's manifest.json.

    dynshield manifest policies/env1/ours          # after copying a trained run's files there
    dynshield manifest --check policies/*/*        # exit 2 naming the first damaged file
"""
from __future__ import annotations

import argparse
import os
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield manifest", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", help="policy folders (task.pt, supervisor.pt, config.json)")
    p.add_argument("--check", action="store_true", help="verify instead of writing")
    args = p.parse_args(argv)
    from ..core.manifest import LISTED, PolicyFileError, verify, write_manifest  # noqa: PLC0415

    for folder in args.folders:
        if not os.path.isfile(os.path.join(folder, "task.pt")):
            print(f"error: {folder}: no task.pt; expected a policy folder", file=sys.stderr)
            return 2
        if not args.check:
            print(write_manifest(folder))
            continue
        try:
            for name in LISTED:
                path = os.path.join(folder, name)
                if os.path.exists(path) and not verify(path):
                    raise PolicyFileError(f"{folder}: no manifest.json")
        except PolicyFileError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"{folder}: ok")
    return 0
