# The paper's Table A at CPU scale: the four MuJoCo tasks with narrow bags (lengths 25-200,
# intervals -10..10), every method of the table beside the dense-reward oracle and uniform,
# 3 seeds, 100k steps, the default profile. 96 runs of 15-25 minutes on one core each:
#   rlbr sweep experiments/cpu-table-a.yaml --out benchmarks/results/cpu-tables/table-a --max-parallel 1
#   rlbr report benchmarks/results/cpu-tables --aggregate --plots
name: cpu-table-a
envs: [Hopper-v5, Walker2d-v5, HalfCheetah-v5, Ant-v5]
bags: [narrow]
methods: [oracle, sac, uniform, ircr, rrd, lirpg, hc, rbt]
seeds: [0, 1, 2]
steps: 100000
overrides: {eval_every: 5000, eval_episodes: 10, checkpoint_every: 10000}
