# Learning on DeepMind Control walker-walk with bags of 100 steps: the learned redistributions
# beside oracle, uniform and ircr, 5 seeds, 100k steps, evaluated every 5000 steps, default
# profile (benchmarks/results/learning-walker/):
#   rlbr sweep experiments/learning-walker.yaml --max-parallel 2
#   rlbr report runs/learning-walker/dmc_walker-walk --plots
name: learning-walker
envs: ["dmc:walker-walk"]
bags: [fixed:100]
methods: [oracle, uniform, ircr, rrd, rbt]
seeds: [0, 1, 2, 3, 4]
steps: 100000
overrides: {eval_every: 5000, eval_episodes: 10}
