# Ours on Tailgate with the policy advantage-weighted (docs/methods.md, "Continuous actions" and
# "A critic that sees the last step"): with continuous actions the critic can only choose among
# the candidate codes, so the policy itself is trained as HIQL's low-level policy - each step's
# loss weighted by exp(0.5 A_t), A_t = Q(s_t, a_t) - V(s_t) standardised - on its own code.
# Its critic takes expectile 0.5 (IQL keeps the locomotion 0.7), the behaviour's own Q, and like
# every Tailgate critic reads the previous observation (tailgate.yaml). 5 bench seeds: 0.669 / 0%
# crashes at d_mark 30, 0.675 / 0% at 40 (BC 0.583 / 10.6%, 0.634 / 4.2%); at d_mark 50, this
# task's default, still below BC (0.584 / 12% vs 0.607 / 7%; 0.598 / 8.8% unweighted) - open.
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
      # exp(0.5 A) rather than exp(A): over the 5 bench seeds 0 crashes at d_mark 40 instead of
      # 1 of 500, and 0.584 instead of 0.560 at d_mark 50 (docs/methods.md, "A critic that sees
      # the last step")
      adv_beta: 0.5
