"""Paired test of two rollout files from different folders (two recipes' checkpoints on the same episodes).

`evaluate.py --tables-only` pairs the conditions of one folder; a recipe comparison (a pretrained tactile
encoder against the scratch one, say) pairs the same condition across two folders. The same fairness checks
(reset seeds, predicate, horizon) as a table's, then successes, discordant episodes and the exact McNemar p:

    python -m tools.pair_records reports/tactile_pretrain/v3/dev/insert_hole/act.jsonl \\
        reports/touch/v3/dev/insert_hole/act.jsonl
"""
from __future__ import annotations

import argparse
import os

import report


def pair_files(a: str, b: str) -> tuple[tuple[int, int], tuple[int, int], report.Paired]:
    """(successes, rollouts) of each file and their paired difference over the episodes both ran."""
    tally, outcomes = report.Tally(), []
    for path in (a, b):
        task, condition = os.path.basename(os.path.dirname(path)), os.path.basename(path)[:-len(".jsonl")]
        records = report.checked_records(tally, path, task, condition)
        if not records:
            raise SystemExit(f"{path}: no rollout records; give a <task>/<condition>.jsonl file evaluate.py wrote")
        outcomes.append({e: bool(r["success"]) for e, r in records.items()})
    counts = [(sum(o.values()), len(o)) for o in outcomes]
    return counts[0], counts[1], report.paired(*outcomes)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="A: a <task>/<condition>.jsonl rollout file")
    ap.add_argument("b", help="B: another file of the same task (its tasks' folder name must match)")
    args = ap.parse_args()
    if os.path.basename(os.path.dirname(args.a)) != os.path.basename(os.path.dirname(args.b)):
        raise SystemExit(f"{args.a} and {args.b}: files of two tasks; pair files of one task")
    (ka, na), (kb, nb), d = pair_files(args.a, args.b)
    print(f"A {ka}/{na}  B {kb}/{nb}  A minus B {report.paired_text(d)}")


if __name__ == "__main__":
    main()
