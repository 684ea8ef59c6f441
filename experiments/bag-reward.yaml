# Non-sum bag rewards (design.md, "Bag reward"; methods-new.md §4): Hopper-v5 with fixed:100 bags
# that report their mean or their 0.99-discounted sum from the bag's first step instead of the
# sum. uniform, rrd, lrr and rbt read both aggregates as weighted sums (methods-new.md §4.3).
# Evaluation is always the true return. The sum and the oracle (which trains on the true step
# reward, whatever the bags report) are benchmarks/results/learning-hopper's runs of the same
# setting. Each value gets its own tree, <out>/bag_reward="<V>"/Hopper-v5/...; 24 runs:
#   rlbr sweep experiments/bag-reward.yaml --out benchmarks/results/bag-reward --max-parallel 1
#   rlbr report benchmarks/results/bag-reward
name: bag-reward
envs: [Hopper-v5]
bags: [fixed:100]
methods: [uniform, rrd, lrr, rbt]
seeds: [0, 1, 2]
steps: 100000
overrides: {eval_every: 5000, eval_episodes: 10, checkpoint_every: 10000}
vary:
  bag_reward: [mean, "discounted:0.99"]
