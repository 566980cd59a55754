# IQL (Kostrikov et al. 2022) as CORL writes it: expectile V, twin Q with a Polyak target,
# advantage-weighted actor. max_steps counts whole IQL updates (V, Q and actor once each).
kind: value
params:
  gamma: 0.99
  expectile: 0.7
  # beta: 10 on binary rewards, else 3 (stages/value.py, "Settings from the data"); set it
  # here or in an experiment to fix it
  # n_critics: 2 (IQL's twins); ours (d2t2-steer, d2t2-steer-n) gets 5 by the same rules, its
  # actor's band being their spread (docs/methods.md, "A band from five critics")
  tau: 0.005
  hidden_dim: 256
  n_hidden: 2
  lr: 0.0003
trainer:
  max_steps: 5000
