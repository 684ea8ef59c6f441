# The paper's ablation figure: RBT against itself without the bidirectional attention layer,
# without next-state prediction, and without both; 6 seeds, 1e6 steps (methods.md §8).
# The paper does not say which bags; we use fixed:100, the length of its case study.
# `rlbr report --plots` draws it as ablation.png.
name: ablation
envs: [Ant-v5, Hopper-v5, HalfCheetah-v5, Walker2d-v5]
bags: [fixed:100]
methods: [rbt, rbt-nobidir, rbt-nostate, rbt-none]
seeds: [0, 1, 2, 3, 4, 5]
steps: 1000000
profile: paper
overrides: {eval_every: 5000, eval_episodes: 10}
slurm: {time: 1440, cpus: 4, gpus: 1, mem: 32G, runs_per_job: 4}
