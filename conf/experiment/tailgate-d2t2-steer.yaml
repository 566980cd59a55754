# Ours on Tailgate with the policy advantage-weighted (docs/methods.md, "Continuous actions"):
# with continuous actions the critic can only choose among the candidate codes, whose actions
# differ little here, so the policy itself is trained as HIQL's low-level policy - each step's
# loss weighted by exp(A_t), A_t = Q(s_t, a_t) - V(s_t) standardised - on its own steering code.
extends: tailgate
method: d2t2-steer
stages:
  guidance:
    params:
      head: codebook
  latent:
    params:
      input_column: guidance_code
  policy:
    params:
      weighting: advantage
