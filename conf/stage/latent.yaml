# The optional VAE over g_zeta's outputs (eq. 7); D2T2 feeds the posterior mean to the policy.
kind: latent
params:
  latent_dim: 8
  hidden_dim: 128
  n_hidden: 2
  kl_weight: 1.0
  lr: 0.001
trainer:
  max_steps: 300
