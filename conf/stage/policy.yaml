# The decision-transformer family (Algorithm 2); the method picks the conditioning token.
# Sized as conf/stage/guidance.yaml (the recipe tasks' defaults; `size=paper` for DT's sizes).
kind: policy
params:
  n_embd: 32
  n_layer: 2
  n_head: 2
  dropout: 0.1
  lr: 0.001
  warmup_steps: 50
trainer:
  max_steps: 500
