# Task base: the gambling MDP, where the luckiest return (the gamble's +5) has the worst
# expectation (-5 against a sure +1). DT conditioned on the top return gambles; a value does not
# (tests/test_thesis.py; D2T2's result and why: docs/methods.md).
description: Gambling MDP, 3 decisions, choices visible, uniform behaviour
method: d2t2
steering_gamma: 0.85
env:
  config: gambling
  kwargs:
    steps: ${data.recipe_params.steps}
    state: ${data.recipe_params.state}
data: gambling
stages:
  value:
    config: value
    params:
      hidden_dim: 64
      # V close to the best in-sample Q: VDT is evaluated on V (docs/methods.md, deviation 1)
      expectile: 0.99
    trainer:
      max_steps: 2000
  guidance:
    config: guidance
  latent:
    config: latent
  policy:
    config: policy
    params:
      dropout: 0.0
evaluation:
  episodes: 200
  num_envs: 20
registered_model_name: gambling-${method}
# `size=paper`: the sizes before issue 28 (batches of 64, 3000 critic updates, 2-layer 2-head
# transformers; the policy 3000 steps: DT needs them, at dropout 0, to learn its rtg
# conditioning here, docs/methods.md)
sizes:
  paper:
    data.batch_size: 64
    stages.value.trainer.max_steps: 3000
    stages.guidance.params.lr: 0.0003
    stages.guidance.params.warmup_steps: 200
    stages.guidance.trainer.max_steps: 800
    stages.latent.trainer.max_steps: 800
    stages.policy.params.lr: 0.0003
    stages.policy.params.warmup_steps: 200
    stages.policy.trainer.max_steps: 3000
