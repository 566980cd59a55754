# Stochastic FrozenLake 4x4 (paper Fig. 2b): every method x the probability p of moving in the
# intended direction (data and evaluation env follow p), 5 seeds. 6 x 6 x 5 = 180 trials; the
# value stage is shared by vdt, iql, d2t2-n and d2t2 of the same p and seed. Budgets: the
# experiment's defaults, which docs/results.md measures with `benchmarks/methods.py` (DT(t)
# and the hindsight variants included, a new dataset per seed); this sweep is the same grid as
# Ray Tune trials with MLflow child runs.
description: FrozenLake methods x p, 5 seeds, % of the exact optimal success probability
experiment: frozenlake-d2t2
fixed:
  evaluation.episodes: 100
space:
  method:
    grid: [bc, dt, vdt, iql, d2t2-n, d2t2]
    title: method
  data.recipe_params.p:
    grid: [0.33, 0.5, 0.6, 0.7, 0.8, 1.0]
    title: p (intended-move probability)
seeds: [0, 1, 2, 3, 4]
metric: pct_optimal
mode: max
report: [pct_optimal, success_rate, return_mean]
resources: {cpu: 1}
max_failures: 1
