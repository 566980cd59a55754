# Shared by the Gym-MuJoCo tasks of the paper's Table 3 (abstract: a name starting with `_` is
# not a task). Minari's `mujoco/` datasets are downloaded on your machine:
#   pip install "minari[hf]"; minari download mujoco/hopper/medium-v0
# Appendix C.4: "we follow the hyper-parameters and codebase used in (Chen et al., 2021) with
# the well-trained Q-learning model under the hyper-parameters in (Kostrikov et al., 2022)":
# DT's gym settings (K = 20, 128 wide, 3 layers, 1 head, dropout 0.1, lr 1e-4, 10k warmup,
# batch 64, 100k updates) and IQL's locomotion ones (expectile 0.7, beta 3, CORL's reward
# scale, derived by the pipeline). The paper gives no eq. 4 discount for D4RL: 0.85 as on its
# other tasks (appendix C: [0.7, 0.95]). docs/d4rl.md lists every choice and the paper's scores.
method: d2t2
steering_gamma: 0.85
data:
  context_length: 20
  batch_size: 64
stages:
  value:
    config: value
    trainer:
      max_steps: 100000
  guidance:
    config: guidance
    params:
      n_embd: 128
      n_layer: 3
      n_head: 1
      dropout: 0.1
      lr: 0.0001
      warmup_steps: 10000
    trainer:
      max_steps: 100000
  latent:
    config: latent
    trainer:
      max_steps: 2000
  policy:
    config: policy
    params:
      n_embd: 128
      n_layer: 3
      n_head: 1
      dropout: 0.1
      lr: 0.0001
      warmup_steps: 10000
    trainer:
      max_steps: 100000
evaluation:
  episodes: 10
  num_envs: 10
