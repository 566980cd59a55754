# g_zeta (eq. 5): a causal transformer over s_{t-k..t} regressing the steering target G_t.
# Sized for the recipe tasks (16-state FrozenLake, 4-dim Tailgate, PointMaze), as their tables
# measure them (docs/results.md; docs/benchmarks.md, "Choosing the defaults"): a task may go
# smaller where that kept every method's score (FrozenLake: one layer, one head); the paper's DT
# sizes are each task's `size=paper`, and the D4RL tasks set their own.
kind: guidance
params:
  n_embd: 32
  n_layer: 2
  n_head: 2
  dropout: 0.1
  lr: 0.001
  warmup_steps: 50
trainer:
  max_steps: 500
