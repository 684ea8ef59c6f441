# SAC's view of the labels: the methods whose agent is SAC on per-step labels, each as it is and
# under --reward-norm bag-rate (ircr's running min-max map on the per-step scale), on Hopper
# fixed:100 at the CPU budget of experiments/learning-hopper.yaml (benchmarks/results/reward-norm/).
# ircr has its own map and is refused here. Each value gets its own tree,
# <out>/reward_norm="<V>"/Hopper-v5/...; `rlbr report <out>` gives each method and value a column.
name: reward-norm
envs: [Hopper-v5]
bags: [fixed:100]
methods: [oracle, uniform, rrd, rbt]
seeds: [0, 1, 2, 3, 4]
steps: 100000
overrides: {eval_every: 5000, eval_episodes: 10}
vary:
  reward_norm: [none, bag-rate]
slurm: {time: 240, cpus: 2, mem: 16G, runs_per_job: 2}
