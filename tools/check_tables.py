"""Does every committed table rebuild identically from its records?

    python -m tools.check_tables [FOLDER ...]        # from the repository root; default: every folder
                                                     # under reports/ with a table1.md

For each folder it regenerates, in memory, what `python evaluate.py --tables-only --results FOLDER` would
write (`report.table_outputs`) and compares it byte for byte with the committed files. A table that differs
is stale (its records changed after it was built) or was edited by hand; both are errors. Prints one line
per folder and exits 1 if any differs.
"""
from __future__ import annotations

import os
import sys

import report


def table_folders(root: str = "reports") -> list[str]:
    return sorted(d for d, _, files in os.walk(root) if "table1.md" in files)


def stale_files(folder: str) -> list[str]:
    """The outputs of `folder` whose committed bytes differ from a rebuild (or that are missing)."""
    stale = []
    for name, data in report.table_outputs(folder).items():
        path = os.path.join(folder, name)
        if not os.path.isfile(path) or open(path, "rb").read() != data:
            stale.append(name)
    return stale


def main(argv: list[str] | None = None) -> int:
    folders = (argv if argv is not None else sys.argv[1:]) or table_folders()
    bad = 0
    for folder in folders:
        stale = stale_files(folder)
        bad += bool(stale)
        print(f"{'STALE' if stale else 'same':6s}{folder}" + (f": {', '.join(stale)}" if stale else ""), flush=True)
    print(f"{len(folders)} folders: " + (f"{bad} do not rebuild identically" if bad else "every table rebuilds identically"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
