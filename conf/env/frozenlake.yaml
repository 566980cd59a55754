# Stochastic FrozenLake 4x4 (gymnasium's FrozenLake-v1 with success_rate = p), one-hot states,
# time limit 100. Evaluation uses the same p as the data.
id: d2t2/StochasticFrozenLake-v0
kwargs:
  p: 0.6
  map_name: 4x4
