# Task base: stochastic FrozenLake 4x4 at p = 0.6 (paper Fig. 2b). The env follows the data's p.
# `frozenlake-METHOD` experiments extend this file and set the method.
description: Stochastic FrozenLake 4x4 (p = 0.6), 1000 epsilon-greedy episodes
method: d2t2
steering_gamma: 0.85
env:
  config: frozenlake
  kwargs:
    p: ${data.recipe_params.p}
    map_name: ${data.recipe_params.map_name}
data: frozenlake
stages:
  value:
    config: value
    # 4x the transitions of data.batch_size per IQL update: the weak data's critic needs them
    # (benchmarks/diagnostics/value_check.py; figures in docs/results.md, the value check)
    batch_size: 512
    params:
      # issue 16: a sparse goal-reaching task on rewards scaled by CORL's rule (x 100 here),
      # undiscounted (gamma 1: the return within the 100-step limit is the objective, and its
      # optimum is time-dependent, more than the best stationary policy gets;
      # docs/methods.md). The value stage's rules from the data (stages/value.py, "Settings
      # from the data") take it from there: the 0/1 rewards get the IQL paper's AntMaze beta
      # 10; gamma 1 makes the critic time-aware, relabels every transition at every time and
      # bounds its targets by the data's returns (0 and 1): unbounded, V(start) diverged at
      # p = 1 (docs/results.md, the value check).
      # Expectile 0.99, not the paper's 0.9: V is an expectile over the data's actions, and an
      # epsilon-greedy behaviour rarely takes the best one; at 0.95 IQL's own fixed point on
      # the data stays well below the optimum (benchmarks/diagnostics/value_check.py).
      expectile: 0.99
      # 96 wide, not 128: as good a critic on the value check at 0.57x the FLOPs
      # (docs/benchmarks.md, "Choosing the defaults")
      hidden_dim: 96
      gamma: 1.0
      # a faster target and step size than CORL's (3e-4, 0.005): 5000 updates propagate the
      # goal's value over ~40-step paths (benchmarks/diagnostics/value_check.py)
      lr: 0.001
      tau: 0.02
  # One layer and one head (the stage defaults have two of each): every method's 5-seed score
  # held on the epsilon-greedy data at p = 0.6 (docs/benchmarks.md, "Choosing the defaults"),
  # an update costs ~40% less, and a 1-layer model evaluates exactly on its KV cache
  guidance:
    config: guidance
    params:
      n_layer: 1
      n_head: 1
  latent:
    config: latent
  policy:
    config: policy
    params:
      n_layer: 1
      n_head: 1
evaluation:
  episodes: 100
  num_envs: 10
registered_model_name: frozenlake-${method}
# `size=paper`: the sizes before issue 28 (DT's shape: 64 wide, 3 layers, 4 heads, dropout 0.1,
# 3000 steps of batches of 64, a 128-wide critic), ~15 minutes here instead of ~1
sizes:
  paper:
    data.batch_size: 64
    stages.value.params.hidden_dim: 128
    stages.guidance.params.n_embd: 64
    stages.guidance.params.n_layer: 3
    stages.guidance.params.n_head: 4
    stages.guidance.params.dropout: 0.1
    stages.guidance.params.lr: 0.0003
    stages.guidance.params.warmup_steps: 200
    stages.guidance.trainer.max_steps: 3000
    stages.latent.trainer.max_steps: 2000
    stages.policy.params.n_embd: 64
    stages.policy.params.n_layer: 3
    stages.policy.params.n_head: 4
    stages.policy.params.dropout: 0.1
    stages.policy.params.lr: 0.0003
    stages.policy.params.warmup_steps: 200
    stages.policy.trainer.max_steps: 3000
