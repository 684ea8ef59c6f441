# Bags that report their largest step reward (--bag-reward max): only methods that assume no
# decomposition read it (sac: R(B) at the bag's end; uniform: the constant c with max(c..c) = R(B)
# on every step; ircr: R(B) on every step, min-max normalised); rrd, lrr and rbt refuse it.
# Same setting as experiments/bag-reward.yaml; 9 runs:
#   rlbr sweep experiments/bag-reward-max.yaml --out benchmarks/results/bag-reward --max-parallel 1
name: bag-reward-max
envs: [Hopper-v5]
bags: [fixed:100]
methods: [sac, uniform, ircr]
seeds: [0, 1, 2]
steps: 100000
overrides: {eval_every: 5000, eval_episodes: 10, checkpoint_every: 10000}
vary:
  bag_reward: [max]
