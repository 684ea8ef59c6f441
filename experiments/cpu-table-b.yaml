# The paper's Table B at CPU scale: sparse-reward DMC with the whole trajectory as one bag,
# every method of the table beside the dense-reward oracle, 3 seeds, 100k steps, the default
# profile. 48 runs of 15-25 minutes on one core each:
#   rlbr sweep experiments/cpu-table-b.yaml --out benchmarks/results/cpu-tables/table-b --max-parallel 1
#   rlbr report benchmarks/results/cpu-tables --aggregate --plots
name: cpu-table-b
envs: [dmc:ball_in_cup-catch, dmc:reacher-hard]
bags: [traj]
methods: [oracle, sac, ircr, rrd, hc, shaping, lirpg, rbt]
seeds: [0, 1, 2]
steps: 100000
overrides: {eval_every: 5000, eval_episodes: 10, checkpoint_every: 10000}
