#!/bin/bash
# Old against new code in the real training loop: alternating fresh processes, each training the baseline STEPS
# steps from scratch on the same demos (data/); prints each run's last log.jsonl record (sec_per_step: the mean
# over its steps, like the loop's own log). Checkpoints are removed after each run.
# Usage (repository root): bash reports/speed/scripts/old_new_loop.sh OLD_WORKTREE TASK STEPS PAIRS
# e.g. git worktree add /tmp/oldwt 9ab3716; bash reports/speed/scripts/old_new_loop.sh /tmp/oldwt lift_can 100 2
set -e
OLD=$1; TASK=$2; STEPS=$3; PAIRS=$4
NEW=$PWD; PY=$NEW/.venv/bin/python
for i in $(seq "$PAIRS"); do
  for v in old new; do
    R=$(mktemp -d /tmp/old_new_$v.XXXX)
    if [ $v = old ]; then DIR=$OLD; else DIR=$NEW; fi
    (cd "$DIR" && $PY train.py --arm act --task "$TASK" --steps "$STEPS" --runs "$R" --data "$NEW/data" > "$R/out" 2>&1)
    echo "$v $i $(tail -1 "$R/cpu/$TASK/act/log.jsonl")"
    rm -rf "$R"
  done
done
