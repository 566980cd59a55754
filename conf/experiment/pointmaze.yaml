# Task base: PointMaze (stitching). Needs `pip install -e ".[tasks]"`.
description: PointMaze umaze, noisy waypoint-controller episodes
method: d2t2
steering_gamma: 0.99
env:
  config: pointmaze
data: pointmaze
stages:
  value:
    config: value
    params:
      expectile: 0.9
      beta: 10.0
    trainer:
      # issue 16: at 2000 IQL updates (the bench's budget until Dec 18) IQL's own actor scored
      # 62 against BC's 84 on umaze (ten seeds); at 10000, 99.7 (docs/results.md, PointMaze)
      max_steps: 10000
  guidance:
    config: guidance
  latent:
    config: latent
  policy:
    config: policy
evaluation:
  episodes: 50
  num_envs: 10
registered_model_name: pointmaze-${method}
