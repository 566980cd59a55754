# g_zeta (eq. 5): a causal transformer over s_{t-k..t} regressing the steering target G_t.
# Sized for the recipe tasks (16-state FrozenLake, 4-dim Tailgate, PointMaze): the cheapest
# setting that kept every method's 5-seed score (docs/results.md, docs/benchmarks.md "Choosing
# the defaults"); the paper's DT sizes are each task's `size=paper`, the D4RL tasks set their own.
kind: guidance
params:
  n_embd: 32
  n_layer: 1
  n_head: 1
  dropout: 0.1
  lr: 0.001
  warmup_steps: 50
trainer:
  max_steps: 500
