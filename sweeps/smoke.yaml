# The install check: `d2t2 sweep sweeps/smoke.yaml` (about 1.5 minutes on 2 cores, fresh home).
# Policy depth {1, 2} x two seeds on a smoke-sized Tailgate run (40 episodes, 4 steps per stage,
# 2 evaluation episodes). The value, guidance and latent stages do not read n_layer: each seed
# trains them once and both depths reuse them; only the policy trains per trial.
description: Smoke sweep - tailgate-d2t2, policy layers in {1, 2}, 2 seeds, smoke budgets
experiment: tailgate-d2t2
smoke: true
space:
  stages.policy.params.n_layer:
    grid: [1, 2]
    title: policy transformer layers
seeds: [0, 1]
metric: return_mean
mode: max
resources: {cpu: 1}
max_failures: 1
