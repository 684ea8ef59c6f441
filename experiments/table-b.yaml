# The paper's Table B: sparse-reward DMC, the whole trajectory one bag (methods.md §2.4 and §8).
name: table-b
envs: [dmc:ball_in_cup-catch, dmc:reacher-hard]
bags: [traj]
methods: [sac, ircr, rrd, hc, shaping, lirpg, rbt]
seeds: [0, 1, 2, 3, 4, 5]
steps: 1000000
profile: paper
overrides: {eval_every: 5000, eval_episodes: 10}
slurm: {time: 1440, cpus: 4, gpus: 1, mem: 32G, runs_per_job: 4}
