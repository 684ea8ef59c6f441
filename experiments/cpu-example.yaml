# A small sweep for a CPU: 2 envs x 2 bag settings x 4 methods x 2 seeds = 32 runs of 8000 steps,
# with smaller SAC networks. About 40 minutes on two cores:
#   rlbr sweep experiments/cpu-example.yaml --max-parallel 2
#   rlbr report runs/cpu-example --plots
name: cpu-example
envs: [Pendulum-v1, Hopper-v5]
bags: [fixed:25, traj]
methods: [oracle, sac, uniform, ircr]
seeds: [0, 1]
steps: 8000
overrides:
  start_steps: 1000
  eval_every: 1000
  eval_episodes: 5
  log_every: 500
  checkpoint_every: 4000
  sac: {hidden_dims: [128, 128]}
