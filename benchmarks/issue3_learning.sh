#!/usr/bin/env bash
# Learning benchmark of the methods without a learned reward model (issue 3):
#   Pendulum-v1, traj bags, 5 seeds, 20k steps (eval every 1000 steps);
#   Hopper-v5, fixed:100 bags, 3 seeds, 100k steps (eval every 5000 steps).
# Every run is `rlbr train ... --resume`, so rerunning this script continues unfinished runs from
# their checkpoints and skips finished ones. Two workers, each pinned to one core, niced so the
# machine stays usable.
# Usage: OUT=/path/to/runs bash benchmarks/issue3_learning.sh
set -u
OUT=${OUT:-runs/issue3}
METHODS="oracle sac uniform ircr"
jobs() {
  for seed in 0 1 2 3 4; do for m in $METHODS; do
    echo "--env Pendulum-v1 --bags traj --method $m --seed $seed --steps 20000 --eval-every 1000"
  done; done
  for seed in 0 1 2; do for m in $METHODS; do
    echo "--env Hopper-v5 --bags fixed:100 --method $m --seed $seed --steps 100000"
  done; done
}
mkdir -p "$OUT/logs"
worker() {  # worker CORE: runs every other job of the list
  jobs | awk -v w="$1" 'NR % 2 == w' | while read -r args; do
    log="$OUT/logs/$(echo "$args" | tr -c 'A-Za-z0-9.:-' '_').log"
    echo "$(date -u +%FT%TZ) core $1: rlbr train $args"
    nice -n 10 taskset -c "$1" rlbr train $args --out "$OUT" --resume --no-progress >> "$log" 2>&1 \
      || echo "$(date -u +%FT%TZ) core $1: FAILED ($log): $args"
  done
}
worker 0 & worker 1 & wait
