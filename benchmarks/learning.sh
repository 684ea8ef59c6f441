#!/usr/bin/env bash
# Learning benchmark: every method on
#   Pendulum-v1, traj bags, 5 seeds, 20k steps (eval every 1000 steps);
#   Hopper-v5 (or any other ENV), fixed:100 bags, 3 seeds, 100k steps (eval every 5000 steps).
# Runs go in the order of JOBS (its lines: ENV METHOD [SEED...], the seeds defaulting to those
# above), so the first lines finish first.
# Every run is `rlbr train ... --resume`, so rerunning this script continues unfinished runs from
# their checkpoints and skips finished ones. Two workers, each pinned to one core and niced so the
# machine stays usable, take the next unclaimed run when they are free.
# Usage: OUT=/path/to/runs [JOBS="Pendulum-v1 rbt
# Hopper-v5 rbt 3 4"] [CORES="0 1"] [EXTRA="--hc.history gru"] bash benchmarks/learning.sh
# (one worker per core of CORES; EXTRA is added to every run's flags: give such runs their own OUT,
# since the run directories are named by env, bags, method and seed only; TRAIN replaces
# `rlbr train`, e.g. TRAIN="python my_probe.py" for a method that a script registers)
set -u
OUT=${OUT:-runs/learning}
JOBS=${JOBS:-$(for m in oracle sac uniform ircr rrd rbt hc lirpg shaping rnd; do
  echo "Pendulum-v1 $m"; echo "Hopper-v5 $m"; done)}
jobs() {
  echo "$JOBS" | while read -r env m seeds; do
    [ -z "$env" ] && continue
    if [ "$env" = Pendulum-v1 ]; then
      for seed in ${seeds:-0 1 2 3 4}; do
        echo "--env Pendulum-v1 --bags traj --method $m --seed $seed --steps 20000 --eval-every 1000"
      done
    else
      for seed in ${seeds:-0 1 2}; do
        echo "--env $env --bags fixed:100 --method $m --seed $seed --steps 100000"
      done
    fi
  done
}
rm -rf "$OUT/claims"; mkdir -p "$OUT/logs" "$OUT/claims"
worker() {  # worker CORE: runs every job no other worker has claimed (mkdir is atomic)
  jobs | while read -r args; do
    name=$(echo "$args" | tr -c 'A-Za-z0-9.:-' '_')
    mkdir "$OUT/claims/$name" 2>/dev/null || continue
    log="$OUT/logs/$name.log"
    echo "$(date -u +%FT%TZ) core $1: ${TRAIN:-rlbr train} $args"
    nice -n 10 taskset -c "$1" ${TRAIN:-rlbr train} $args ${EXTRA:-} --out "$OUT" --resume --no-progress \
      >> "$log" 2>&1 || echo "$(date -u +%FT%TZ) core $1: FAILED ($log): $args"
  done
}
for core in ${CORES:-0 1}; do worker "$core" & done; wait
