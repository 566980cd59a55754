# Task base: Tailgate driving with the stop mark at d_mark = 50 m (paper Fig. 2a, Table 4).
# Context 5 and gamma 0.85 are the appendix's best settings (Tables 5 and 8).
description: Tailgate driving, d_mark = 50 m, 2800 IDM-driver episodes
method: d2t2
steering_gamma: 0.85
env:
  config: tailgate
  kwargs:
    d_mark: ${data.recipe_params.d_mark}
data: tailgate
stages:
  value:
    config: value
    params:
      # the critic reads (s_t, s_{t-1}): one observation cannot tell a braking lead from an
      # accelerating one, and the Markov critic's own actor crashed twice as often as the data
      # at d_mark 50 (docs/methods.md, "A critic that sees the last step")
      previous_observation: true
    trainer:
      # issue 16: at 2000 IQL updates the critic has not yet carried the crash penalty back to
      # the headway chosen 10-20 steps earlier (its actor crashes in ~50% of the d_mark-30
      # episodes, 0-9% at 10000; docs/results.md, Tailgate)
      max_steps: 10000
  guidance:
    config: guidance
  latent:
    config: latent
  policy:
    config: policy
    trainer:
      # issue 31: every policy method of this task ends with an exponential moving average of
      # its weights (~ the last 100 updates). At d_mark 50 one seed's last-step policy crashed
      # in ~30% of its episodes, a different seed at each budget tried (500 to 3000 updates);
      # averaged, every seed crashes in 5-7% at 500 and at 3000 (docs/methods.md, "An
      # average of the policy's weights")
      ema_decay: 0.99
evaluation:
  episodes: 100
  num_envs: 10
actor:
  # issue 31: ours' proposals lie within 0.06 nats of the Gaussian head's mode (a third of a
  # std; the default 0.5 is one std). With the averaged policies above, the critic's picks
  # further out are where it exploits its underpricing of d_mark 50's crashes (one held-out
  # seed crashed in 14% of its episodes at 0.5, BC in 3%); nearer the mean they cannot correct
  # a policy whose mean drives too close (a held-out d_mark-40 seed: 6% at 0.03, 1% at 0.06,
  # 0% at 0.5). Of the floors screened, 0.06 lost the fewest episodes to either on 10 seeds
  # (docs/methods.md, "The proposals' floor with averaged policies")
  proposal_floor: 0.06
registered_model_name: tailgate-${method}
# `size=paper`: the sizes before issue 28 (64 wide, 3000 steps of batches of 64; the policy with
# the appendix's best 4 layers and 8 heads, Tables 6-7), several times the training of the default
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
    stages.policy.params.n_layer: 4
    stages.policy.params.n_head: 8
    stages.policy.params.dropout: 0.1
    stages.policy.params.lr: 0.0003
    stages.policy.params.warmup_steps: 200
    stages.policy.trainer.max_steps: 3000
