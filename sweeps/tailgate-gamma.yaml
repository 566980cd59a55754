# Appendix Table 5 alone: gamma over [0.7, 0.75, 0.8, 0.85, 0.9, 0.95] on tailgate-d2t2 (d_mark = 50), the
# other factors at the paper's best point; budgets as sweeps/tailgate-appendix.yaml (reduced,
# see its header). The combined one-factor sweep shares the centre point between tables.
description: Appendix Table 5 - gamma, 3 seeds, reduced budgets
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
  stages.policy.params.n_layer: 4
  stages.policy.params.n_head: 8
  data.context_length: 5
space:
  steering_gamma:
    grid: [0.7, 0.75, 0.8, 0.85, 0.9, 0.95]
    title: "Table 5: discount factor gamma of the mapping (eq. 4)"
seeds: [0, 1, 2]
metric: return_mean
mode: max
report: [return_mean, crash_rate]
resources: {cpu: 1}
max_failures: 1
reference:
  label: "return (paper, Table 5, 10 seeds)"
  values:
    steering_gamma: {0.7: [0.75, 0.03], 0.75: [0.83, 0.025], 0.8: [0.82, 0.01], 0.85: [0.86, 0.03], 0.9: [0.83, 0.045], 0.95: [0.79, 0.02]}
