# Ours (with the VAE) on Tailgate: as tailgate-d2t2-steer-n.yaml (measured there, without the VAE).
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
      # exp(0.5 A) rather than exp(A): over the 5 bench seeds 0 crashes at d_mark 40 instead of
      # 1 of 500, and 0.584 instead of 0.560 at d_mark 50 (docs/methods.md, "A critic that sees
      # the last step")
      adv_beta: 0.5
