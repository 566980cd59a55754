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
      # the IQL paper's AntMaze expectile (its beta 10 follows from the 0/1 rewards:
      # stages/value.py, "Settings from the data")
      expectile: 0.9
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
    trainer:
      # issue 31: at the recipe tasks' 500 updates every transformer here stayed well below the
      # data's 98.5 on umaze (BC 80.5, D2T2 92.7, ours 88.8); at 2000 each gains (BC 92.5, D2T2
      # 95.3, ours 93.9 at the actor's min_prob of then; docs/results.md, "PointMaze's policies
      # at 2000 updates"). Every policy method of the task.
      max_steps: 2000
evaluation:
  episodes: 50
  num_envs: 10
actor:
  # issue 31: IQL's own action (the value stage's actor) joins ours' proposals, pulled in onto
  # two std of the Gaussian head's mode. Ours' policy alone was ~1 point below IQL's actor on
  # umaze (below IQL less one s.e. on held-out seeds and, with the VAE, on the table's); IQL's
  # action unpulled crashes Tailgate's d_mark 50, so Tailgate leaves it out (docs/methods.md,
  # "IQL's action among PointMaze's proposals")
  value_actor_floor: 2
registered_model_name: pointmaze-${method}
# `size=paper`: the sizes before issue 28 (DT's shape: 64 wide, 3 layers, 4 heads, dropout 0.1,
# 3000 steps of batches of 64)
sizes:
  paper:
    data.batch_size: 64
    stages.guidance.params.n_embd: 64
    stages.guidance.params.n_layer: 3
    stages.guidance.params.n_head: 4
    stages.guidance.params.dropout: 0.1
    stages.guidance.params.lr: 0.0003
    stages.guidance.params.warmup_steps: 200
    stages.guidance.trainer.max_steps: 3000
    stages.latent.trainer.max_steps: 2000
    stages.policy.params.n_embd: 64
    stages.policy.params.n_layer: 3
    stages.policy.params.n_head: 4
    stages.policy.params.dropout: 0.1
    stages.policy.params.lr: 0.0003
    stages.policy.params.warmup_steps: 200
    stages.policy.trainer.max_steps: 3000
