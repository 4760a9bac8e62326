#!/bin/bash
# Fresh process from step 0 vs fresh process resumed from the step-1800 state, 50 steps each, alternating.
cd "$(dirname "$0")/../../.."
P=.venv/bin/python
T=${1:-pull_out_key}   # its baseline trained in runs/zen2
for i in 1 2; do
  rm -rf runs/exp_fresh
  $P train.py --arm act --task $T --steps 50 --runs runs/exp_fresh > runs/exp_fresh_$i.log 2>&1
  echo "fresh $i $(tail -1 runs/exp_fresh/cpu/$T/act/log.jsonl)"
  rm -rf runs/exp_res && mkdir -p runs/exp_res/cpu/$T/act && cp runs/zen2/cpu/$T/act/resume.pt runs/exp_res/cpu/$T/act/
  $P train.py --arm act --task $T --steps 1850 --resume --runs runs/exp_res > runs/exp_res_$i.log 2>&1
  echo "resumed $i $(tail -1 runs/exp_res/cpu/$T/act/log.jsonl)"
done
