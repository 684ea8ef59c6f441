# The paper's case study: RBT's r̂ against the hidden step reward along one Hopper episode with
# bags of 100. `rlbr report --plots` draws it from the run's redistribution.npz (see
# rlbr/experiments/plots.py for that file's contents).
name: case-study
envs: [Hopper-v5]
bags: [fixed:100]
methods: [rbt]
seeds: [0]
steps: 1000000
profile: paper
overrides: {eval_every: 5000, eval_episodes: 10}
slurm: {time: 1440, cpus: 4, gpus: 1, mem: 32G}
