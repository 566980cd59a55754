# Ours (with the VAE) on Tailgate: the settings of tailgate-d2t2-steer-n.yaml, plus the VAE.
extends: tailgate
method: d2t2-steer
stages:
  value:
    params:
      expectile: 0.5
  guidance:
    params:
      head: codebook
  latent:
    params:
      input_column: guidance_code
  policy:
    params:
      weighting: advantage
      # exp(0.5 A) rather than exp(A): why, with the measurements, in docs/methods.md ("A critic
      # that sees the last step")
      adv_beta: 0.5
