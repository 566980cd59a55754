# Ours (with the VAE) on FrozenLake: the actor settings of frozenlake-d2t2-steer-n.yaml (chosen
# there, without the VAE).
extends: frozenlake
method: d2t2-steer
actor:
  q_margin: 0.01
  action_min_prob: 0.0
stages:
  guidance:
    params:
      head: codebook
  latent:
    params:
      input_column: guidance_code
