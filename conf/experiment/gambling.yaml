# Task base: the gambling MDP, where the luckiest return (the gamble's +5) has the worst
# expectation (-5 against a sure +1). DT conditioned on the top return gambles; a value does not.
description: Gambling MDP, 3 decisions, uniform behaviour
method: d2t2
gamma: 0.85
env:
  config: gambling
  kwargs:
    steps: ${data.recipe_params.steps}
data: gambling
stages:
  value:
    config: value
    params:
      hidden_dim: 64
    trainer:
      max_steps: 2000
  guidance:
    config: guidance
    params:
      n_embd: 32
      n_layer: 2
      n_head: 2
    trainer:
      max_steps: 800
  latent:
    config: latent
    trainer:
      max_steps: 800
  policy:
    config: policy
    params:
      n_embd: 32
      n_layer: 2
      n_head: 2
    trainer:
      max_steps: 1000
evaluation:
  episodes: 200
  num_envs: 20
registered_model_name: gambling-${method}
