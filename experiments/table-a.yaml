# The paper's Table A: arbitrary bags, with overlaps and gaps (methods.md §2.3 and §8).
# Narrow: lengths 25-200, intervals -10..10; Broad: lengths 100-200, intervals -40..40.
# Run it smaller on a CPU with e.g. `rlbr sweep experiments/table-a.yaml --scale 0.01`.
name: table-a
envs: [Ant-v5, Hopper-v5, HalfCheetah-v5, Walker2d-v5]
bags: [narrow, broad]
methods: [sac, ircr, rrd, lirpg, hc, rbt]
seeds: [0, 1, 2, 3, 4, 5]
steps: 1000000
profile: paper
overrides: {eval_every: 5000, eval_episodes: 10}    # methods.md §1
slurm: {time: 1440, cpus: 4, gpus: 1, mem: 32G, runs_per_job: 4}
