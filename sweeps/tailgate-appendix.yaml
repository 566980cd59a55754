# The paper's appendix Tables 5-8 (Tailgate, stop mark d_mark = 50 m) in one one-factor sweep:
# gamma, policy layers, attention heads and context k each move alone around the paper's best
# point (gamma 0.85, 4 layers, 8 heads, k 5); the centre point is shared by the four tables, so
# 6 + 4 + 3 + 8 = 21 values are 18 points, x 3 seeds = 54 trials.
#
# REDUCED BUDGET, what ran here (2 CPU cores shared with other work; see docs/results.md):
# 300 IQL updates, 100 steps for g_zeta, 100 for the VAE, 150 for the policy, batch 64,
# n_embd 64, 50 evaluation episodes per trial on the same episode seeds. The paper trains 300k
# timesteps with batch 256, embed 16 and averages 10 seeds: these numbers are not comparable in
# level, only in how they move. Raise the budgets below on a bigger machine (a 300-step policy
# trial took ~3 minutes on the loaded 2 cores). The paper's numbers are in `reference` and
# printed beside ours, labelled.
description: >-
  Appendix Tables 5-8 on tailgate-d2t2 (d_mark = 50), one factor at a time around
  (gamma 0.85, 4 layers, 8 heads, k 5), 3 seeds, reduced budgets (see the file's header).
experiment: tailgate-d2t2
design: one-factor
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
space:
  steering_gamma:
    grid: [0.70, 0.75, 0.80, 0.85, 0.90, 0.95]
    title: "Table 5: discount factor gamma of the mapping (eq. 4)"
  stages.policy.params.n_layer:
    grid: [2, 3, 4, 5]
    title: "Table 6: transformer layers"
  stages.policy.params.n_head:
    grid: [4, 8, 16]
    title: "Table 7: attention heads"
  data.context_length:
    grid: [3, 4, 5, 6, 7, 8, 9, 10]
    title: "Table 8: context k"
centre:
  steering_gamma: 0.85
  stages.policy.params.n_layer: 4
  stages.policy.params.n_head: 8
  data.context_length: 5
seeds: [0, 1, 2]
metric: return_mean
mode: max
report: [return_mean, crash_rate]
resources: {cpu: 1}
max_failures: 1
reference:
  label: "return (paper, Tables 5-8, 10 seeds)"
  values:
    steering_gamma: {0.70: [0.75, 0.03], 0.75: [0.83, 0.025], 0.80: [0.82, 0.01], 0.85: [0.86, 0.03], 0.90: [0.83, 0.045], 0.95: [0.79, 0.02]}
    stages.policy.params.n_layer: {2: [0.83, 0.035], 3: [0.84, 0.019], 4: [0.86, 0.03], 5: [0.84, 0.017]}
    stages.policy.params.n_head: {4: [0.81, 0.06], 8: [0.86, 0.03], 16: [0.85, 0.02]}
    data.context_length: {3: [0.76, 0.06], 4: [0.82, 0.03], 5: [0.86, 0.03], 6: [0.83, 0.055], 7: [0.85, 0.014], 8: [0.81, 0.04], 9: [0.83, 0.027], 10: [0.83, 0.045]}
