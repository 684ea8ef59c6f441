# Learning on Pendulum-v1 with one bag per 200-step episode: every method, 5 seeds, 20k steps,
# evaluated every 1000 steps, default profile (benchmarks/results/learning-pendulum/):
#   rlbr sweep experiments/learning-pendulum.yaml --max-parallel 2
#   rlbr report runs/learning-pendulum/Pendulum-v1 --plots
name: learning-pendulum
envs: [Pendulum-v1]
bags: [traj]
methods: [oracle, sac, uniform, ircr, rrd, rbt, hc, lirpg, shaping, rnd]
seeds: [0, 1, 2, 3, 4]
steps: 20000
overrides: {eval_every: 1000, eval_episodes: 10}
