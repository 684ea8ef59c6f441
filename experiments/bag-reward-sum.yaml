# The sum-bag reference of experiments/bag-reward.yaml, at the same code and in the same folder:
# uniform, rrd, lrr and rbt under sums (the default bag reward) and the oracle (which trains on
# the true step reward, whatever the bags report, so one oracle serves every aggregate). Then
# `rlbr report benchmarks/results/bag-reward` puts the sum row beside the mean and discounted
# rows. Same setting as experiments/bag-reward.yaml; 15 runs:
#   rlbr sweep experiments/bag-reward-sum.yaml --out benchmarks/results/bag-reward --max-parallel 1
name: bag-reward-sum
envs: [Hopper-v5]
bags: [fixed:100]
methods: [oracle, uniform, rrd, lrr, rbt]
seeds: [0, 1, 2]
steps: 100000
overrides: {eval_every: 5000, eval_episodes: 10, checkpoint_every: 10000}
vary:
  bag_reward: [sum]
