# Ours on Tailgate with the policy advantage-weighted (docs/methods.md, "Continuous actions"):
# with continuous actions the critic can only choose among the candidate codes, whose actions
# differ little here, so the policy itself is trained as HIQL's low-level policy - each step's
# loss weighted by exp(A_t), A_t = Q(s_t, a_t) - V(s_t) standardised - on its own steering code.
# Its critic takes expectile 0.5 (IQL keeps the locomotion 0.7): the weights then rank the data's
# actions by the behaviour's own Q, the one-step evaluation; under the lead's random braking it
# cut our crash rate at d_mark 40 from 18% to 5% (5 seeds; docs/results.md, Tailgate).
# Known cost: at d_mark 50, this task's default, the weighting makes ours worse than BC
# (0.529 / 18.6% crashes vs 0.607 / 7.0%; 0.627 / 4.8% without it) - open (docs/results.md).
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
