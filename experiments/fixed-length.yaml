# The paper's fixed-length figure: bags of L = 5 ... 500 steps and trajectory feedback (the
# paper's "9999"), 4 MuJoCo and 4 DMC tasks, all 7 methods, 6 seeds (methods.md §2.1 and §8).
# `rlbr report --plots` draws it as bag-length.png.
name: fixed-length
envs: [Ant-v5, Hopper-v5, HalfCheetah-v5, Walker2d-v5,
       dmc:cheetah-run, dmc:quadruped-walk, dmc:fish-upright, dmc:cartpole-swingup]
bags: [fixed:5, fixed:25, fixed:50, fixed:100, fixed:200, fixed:500, traj]
methods: [sac, ircr, rrd, lirpg, hc, shaping, rbt]
seeds: [0, 1, 2, 3, 4, 5]
steps: 1000000
profile: paper
overrides: {eval_every: 5000, eval_episodes: 10}
slurm: {time: 1440, cpus: 4, gpus: 1, mem: 32G, runs_per_job: 4}
