# Appendix Table 6 alone: stages.policy.params.n_layer over [2, 3, 4, 5] on tailgate-d2t2 (d_mark = 50), the
# other factors at the paper's best point; budgets as sweeps/tailgate-appendix.yaml (reduced,
# see its header). The combined one-factor sweep shares the centre point between tables.
description: Appendix Table 6 - stages.policy.params.n_layer, 3 seeds, reduced budgets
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
  stages.policy.params.n_head: 8
  data.context_length: 5
space:
  stages.policy.params.n_layer:
    grid: [2, 3, 4, 5]
    title: "Table 6: transformer layers"
seeds: [0, 1, 2]
metric: return_mean
mode: max
report: [return_mean, crash_rate]
resources: {cpu: 1}
max_failures: 1
reference:
  label: "return (paper, Table 6, 10 seeds)"
  values:
    stages.policy.params.n_layer: {2: [0.83, 0.035], 3: [0.84, 0.019], 4: [0.86, 0.03], 5: [0.84, 0.017]}
