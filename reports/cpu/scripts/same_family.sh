#!/bin/bash
# Old against new code: the AFM family trained from one baseline, then every logged figure and weight compared.
# Usage (repository root): bash reports/cpu/scripts/same_family.sh OLD_WORKTREE TASK BASELINE_FINAL_PT STEPS [ARMS]
# e.g. git worktree add /tmp/oldwt 849986e; bash reports/cpu/scripts/same_family.sh /tmp/oldwt put_shelf
#      runs/amd_ps/cpu/put_shelf/act/final.pt 40      (runs/cmp_old, runs/cmp_new are overwritten)
set -e
OLD=$1; TASK=$2; BASE=$(realpath "$3"); STEPS=$4; ARMS=${5:-"afm ifm zero-train"}
NEW=$PWD; PY=$NEW/.venv/bin/python
for v in old new; do
  R=$NEW/runs/cmp_$v/$TASK; rm -rf "$R"; mkdir -p "$R/cpu/$TASK/act"; ln "$BASE" "$R/cpu/$TASK/act/final.pt"
done
for arm in $ARMS; do
  (cd "$OLD" && $PY train.py --arm $arm --task $TASK --steps $STEPS --runs $NEW/runs/cmp_old/$TASK --data $NEW/data | tail -2)
  $PY train.py --arm $arm --task $TASK --steps $STEPS --runs $NEW/runs/cmp_new/$TASK | tail -2
done
$PY - "$TASK" $ARMS <<'PY'
import json, sys
import torch
task, arms = sys.argv[1], sys.argv[2:]
for arm in arms:
    paths = [f"runs/cmp_{v}/{task}/cpu/{task}/{arm}" for v in ("old", "new")]
    logs = [[{k: v for k, v in json.loads(line).items() if k != "sec_per_step"} for line in open(f"{p}/log.jsonl")]
            for p in paths]
    old, new = (torch.load(f"{p}/final.pt", weights_only=False)["model"] for p in paths)
    differ = [k for k in old if k not in new or not torch.equal(old[k], new[k])]
    print(f"{arm}: {len(logs[0])} log records, logs equal {logs[0] == logs[1]}, "
          f"weights equal {old.keys() == new.keys() and not differ} {differ[:4]}")
PY
