# Ours on Tailgate with the policy advantage-weighted (docs/methods.md, "Continuous actions" and
# "A critic that sees the last step"): with continuous actions the critic can only choose among
# the candidate codes, so the policy itself is trained as HIQL's low-level policy - each step's
# loss weighted by exp(0.5 A_t), A_t = Q(s_t, a_t) - V(s_t) standardised - on its own code.
# Its critic takes expectile 0.5 (IQL keeps the locomotion 0.7), the behaviour's own Q, and like
# every Tailgate critic reads the previous observation (tailgate.yaml). What it scores against
# the baselines, with the commands: docs/results.md (Tailgate).
extends: tailgate
method: d2t2-steer-n
stages:
  value:
    params:
      expectile: 0.5
  guidance:
    params:
      head: codebook
  policy:
    params:
      weighting: advantage
      # exp(0.5 A) rather than exp(A): why, with the measurements, in docs/methods.md ("A critic
      # that sees the last step")
      adv_beta: 0.5
