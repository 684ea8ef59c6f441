#!/usr/bin/env bash
# Commits every finished run under a sweep's output folder (spec.json, eval.csv, train.csv,
# summary.json, redistribution.npz; never checkpoints, TensorBoard events or logs), so that the
# same sweep rerun on another machine skips it. A run whose summary lacks `random_return` (made
# by code before the loop recorded it) gets it first (benchmarks/random_returns.py). With --watch
# it does so every 5 minutes.
# Usage: bash benchmarks/commit_runs.sh benchmarks/results/cpu-tables [--watch]
set -u
root=${1:?usage: commit_runs.sh DIR [--watch]}
commit_once() {
  local added=0
  while IFS= read -r summary; do
    dir=$(dirname "$summary")
    grep -q '"status": *"finished"' "$summary" || continue
    git ls-files --error-unmatch "$summary" >/dev/null 2>&1 && continue
    grep -q '"random_return"' "$summary" || python "$(dirname "$0")/random_returns.py" "$dir"
    for f in spec.json eval.csv train.csv summary.json redistribution.npz; do
      [ -f "$dir/$f" ] && git add -- "$dir/$f"
    done
    added=$((added + 1))
  done < <(find "$root" -name summary.json -not -path '*/checkpoint/*' | sort)
  if [ "$added" -gt 0 ]; then
    git commit -q -m "Results: $added finished run(s) under $root" -- "$root" && echo "committed $added run(s)"
  fi
}
if [ "${2:-}" = --watch ]; then
  while true; do commit_once; sleep 300; done
else
  commit_once
fi
