#!/usr/bin/env bash
# Starts, or continues, the CPU-scale campaign in the background: one sweep chain per core,
# niced, so that foreground work stays responsive; finished runs are committed every 5 minutes
# (benchmarks/commit_runs.sh), and a rerun skips them.
#   both cores first: the bag-reward sweeps (experiments/bag-reward.yaml, bag-reward-sum.yaml,
#           bag-reward-max.yaml, 48 runs), each core taking the runs the other has not
#           (a run's lock keeps a second sweep off it), core 0 from the sum references on;
#   core 0: then Table A (experiments/cpu-table-a.yaml, 96 runs); beside it the 12 sbx peer runs
#           (benchmarks/peer, its own venv; unfinished ones start over).
#   core 1: then Table B (experiments/cpu-table-b.yaml, 48 runs), whose rbt runs on whole
#           1000-step episodes are the campaign's dearest.
# Usage: bash benchmarks/campaign.sh [CODE]
# CODE is a checkout whose rlbr runs the sweeps (default: this one). A frozen copy keeps edits
# here from reaching running runs: git worktree add --detach /tmp/campaign HEAD.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
code=$(cd "${1:-$repo}" && pwd)
results=$repo/benchmarks/results
logs=$repo/benchmarks/results/cpu-tables/logs
mkdir -p "$logs"
export MUJOCO_GL=egl PYTHONPATH=$code
sweep() {  # core spec out
  echo "nice -n 10 taskset -c $1 rlbr sweep $code/experiments/$2 --out $3 --max-parallel 1"
}
cd "$code"
nohup setsid bash -c "$(sweep 0 bag-reward-sum.yaml "$results/bag-reward"); \
  $(sweep 0 bag-reward-max.yaml "$results/bag-reward"); \
  $(sweep 0 bag-reward.yaml "$results/bag-reward"); \
  $(sweep 0 cpu-table-a.yaml "$results/cpu-tables/table-a")" > "$logs/core0.log" 2>&1 &
nohup setsid bash -c "$(sweep 1 bag-reward.yaml "$results/bag-reward"); \
  $(sweep 1 bag-reward-sum.yaml "$results/bag-reward"); \
  $(sweep 1 bag-reward-max.yaml "$results/bag-reward"); \
  $(sweep 1 cpu-table-b.yaml "$results/cpu-tables/table-b")" > "$logs/core1.log" 2>&1 &
if [ -x "$repo/benchmarks/peer/.venv/bin/python" ]; then
  nohup setsid nice -n 10 taskset -c 0 "$repo/benchmarks/peer/.venv/bin/python" \
    "$repo/benchmarks/peer/sbx_sac.py" --env Hopper-v5 Walker2d-v5 HalfCheetah-v5 Ant-v5 \
    --seeds 0 1 2 --steps 100000 --out "$results/cpu-tables/peer" > "$logs/peer.log" 2>&1 &
else
  echo "no peer venv: see benchmarks/peer/README.md (the peer runs are skipped)" >&2
fi
cd "$repo"
nohup setsid bash -c "bash benchmarks/commit_runs.sh benchmarks/results/cpu-tables --watch & \
  bash benchmarks/commit_runs.sh benchmarks/results/bag-reward --watch" > "$logs/commit.log" 2>&1 &
echo "campaign started: logs in $logs"
