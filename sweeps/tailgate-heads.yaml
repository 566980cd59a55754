# Appendix Table 7 alone: stages.policy.params.n_head over [4, 8, 16] on tailgate-d2t2 (d_mark = 50), the
# other factors at the paper's best point; budgets as sweeps/tailgate-appendix.yaml (reduced,
# see its header). The combined one-factor sweep shares the centre point between tables.
description: Appendix Table 7 - stages.policy.params.n_head, 3 seeds, reduced budgets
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
  data.context_length: 5
space:
  stages.policy.params.n_head:
    grid: [4, 8, 16]
    title: "Table 7: attention heads"
seeds: [0, 1, 2]
metric: return_mean
mode: max
report: [return_mean, crash_rate]
resources: {cpu: 1}
max_failures: 1
reference:
  label: "return (paper, Table 7, 10 seeds)"
  values:
    stages.policy.params.n_head: {4: [0.81, 0.06], 8: [0.86, 0.03], 16: [0.85, 0.02]}
