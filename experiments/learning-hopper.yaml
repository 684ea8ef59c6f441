# Learning on Hopper-v5 with bags of 100 steps: every method, 5 seeds, 100k steps, evaluated
# every 5000 steps, default profile (benchmarks/results/learning-hopper/):
#   rlbr sweep experiments/learning-hopper.yaml --max-parallel 2
#   rlbr report runs/learning-hopper/Hopper-v5 --plots
name: learning-hopper
envs: [Hopper-v5]
bags: [fixed:100]
methods: [oracle, sac, uniform, ircr, rrd, rbt, hc, lirpg, shaping, rnd]
seeds: [0, 1, 2, 3, 4]
steps: 100000
overrides: {eval_every: 5000, eval_episodes: 10}
