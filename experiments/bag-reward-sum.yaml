# The sum-bag reference of lrr for experiments/bag-reward.yaml: the other methods' runs under
# sums (the default bag reward) and the oracle are benchmarks/results/learning-hopper's runs of
# the same setting, which has no lrr. Same setting as experiments/bag-reward.yaml; 3 runs:
#   rlbr sweep experiments/bag-reward-sum.yaml --out benchmarks/results/bag-reward --max-parallel 1
name: bag-reward-sum
envs: [Hopper-v5]
bags: [fixed:100]
methods: [lrr]
seeds: [0, 1, 2]
steps: 100000
overrides: {eval_every: 5000, eval_episodes: 10, checkpoint_every: 10000}
vary:
  bag_reward: [sum]
