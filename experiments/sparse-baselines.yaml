# The paper's appendix figure: RBT against sparse-reward baselines (Shaping, LIRPG, RND) on the
# sparse DMC tasks with trajectory feedback, 6 seeds (methods.md §7.5, §7.6 and §8).
name: sparse-baselines
envs: [dmc:ball_in_cup-catch, dmc:reacher-hard]
bags: [traj]
methods: [shaping, lirpg, rnd, rbt]
seeds: [0, 1, 2, 3, 4, 5]
steps: 1000000
profile: paper
overrides: {eval_every: 5000, eval_episodes: 10}
slurm: {time: 1440, cpus: 4, gpus: 1, mem: 32G, runs_per_job: 4}
