# The paper's window-length sensitivity on Ant: bags of 25, 100 and trajectory feedback, 3 seeds.
# The paper varies the training window ("Seq len") and the relabelling window ("Relabel len")
# over 100 and 500 (its text and its caption disagree on which pair it chose). Our RBT trains and
# relabels on the same bag-aligned windows (methods.md §6), so the two lengths are one field,
# rbt.min_window; each value gets its own tree, <out>/rbt.min_window=<W>/Ant-v5/...
name: sensitivity
envs: [Ant-v5]
bags: [fixed:25, fixed:100, traj]
methods: [rbt]
seeds: [0, 1, 2]
steps: 1000000
profile: paper
overrides: {eval_every: 5000, eval_episodes: 10}
vary:
  rbt.min_window: [100, 200, 500]
slurm: {time: 1440, cpus: 4, gpus: 1, mem: 32G, runs_per_job: 4}
