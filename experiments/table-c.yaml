# The paper's Table C: various-length contiguous bags, 3 seeds (methods.md §2.2 and §8).
# Short: lengths 25-200; Long: lengths 100-500.
name: table-c
envs: [Ant-v5, Hopper-v5, HalfCheetah-v5, Walker2d-v5]
bags: [short, long]
methods: [sac, ircr, rrd, lirpg, hc, rbt]
seeds: [0, 1, 2]
steps: 1000000
profile: paper
overrides: {eval_every: 5000, eval_episodes: 10}
slurm: {time: 1440, cpus: 4, gpus: 1, mem: 32G, runs_per_job: 4}
