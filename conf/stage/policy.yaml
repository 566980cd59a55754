# The decision-transformer family (Algorithm 2); the method picks the conditioning token.
kind: policy
params:
  n_embd: 64
  n_layer: 3
  n_head: 4
  dropout: 0.1
  lr: 0.0003
  warmup_steps: 200
  action_loss: mse
trainer:
  max_steps: 3000
