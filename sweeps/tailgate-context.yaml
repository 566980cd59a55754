# Appendix Table 8 alone: data.context_length over [3, 4, 5, 6, 7, 8, 9, 10] on tailgate-d2t2 (d_mark = 50), the
# other factors at the paper's best point; budgets as sweeps/tailgate-appendix.yaml (reduced,
# see its header). The combined one-factor sweep shares the centre point between tables.
description: Appendix Table 8 - data.context_length, 3 seeds, reduced budgets
experiment: tailgate-d2t2
fixed:
  size: paper                              # the paper-sized models the appendix tables had
  stages.policy.params.n_embd: 64          # divisible by 4, 8 and 16 heads
  stages.policy.params.warmup_steps: 20
  stages.guidance.params.warmup_steps: 20
  stages.value.trainer.max_steps: 300      # IQL updates
  stages.guidance.trainer.max_steps: 100
  stages.latent.trainer.max_steps: 100
  stages.policy.trainer.max_steps: 150
  evaluation.episodes: 50
  evaluation.num_envs: 10
  steering_gamma: 0.85
  stages.policy.params.n_layer: 4
  stages.policy.params.n_head: 8
space:
  data.context_length:
    grid: [3, 4, 5, 6, 7, 8, 9, 10]
    title: "Table 8: context k"
seeds: [0, 1, 2]
metric: return_mean
mode: max
report: [return_mean, crash_rate]
resources: {cpu: 1}
max_failures: 1
reference:
  label: "return (paper, Table 8, 10 seeds)"
  values:
    data.context_length: {3: [0.76, 0.06], 4: [0.82, 0.03], 5: [0.86, 0.03], 6: [0.83, 0.055], 7: [0.85, 0.014], 8: [0.81, 0.04], 9: [0.83, 0.027], 10: [0.83, 0.045]}
