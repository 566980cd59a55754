# g_zeta (eq. 5): a causal transformer over s_{t-k..t} regressing the steering target G_t.
kind: guidance
params:
  n_embd: 64
  n_layer: 3
  n_head: 4
  dropout: 0.1
  lr: 0.0003
  warmup_steps: 200
trainer:
  max_steps: 3000
