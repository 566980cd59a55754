# Ours on FrozenLake (every dataset of the task: epsilon-greedy, `weak`, `mixture`), two actor
# settings over the defaults (docs/methods.md, "Ties and the support on FrozenLake"):
# - q_margin 0.01: the critic overrides the policy's own pick (the most probable code and the
#   greedy action under it) only when its choice is worth more than 0.01 success probability
#   more. The critic is undiscounted and time-aware: on the deterministic map (p = 1) every safe
#   action is worth the goal while time is left, so its argmax among them is a coin flip by noise,
#   and ours bumped into walls until time ran out on some seeds.
# - action_min_prob 0: every action is a candidate for the critic. Every FrozenLake recipe's
#   behaviour is epsilon-greedy (epsilon 0.4, mixture 0.1), so the data tries every action
#   wherever it goes often and the critic is trained on all of them; a threshold on the guided
#   policy's probabilities under a candidate code - where the action is nearly determined by the
#   target - only hid the critic's best action (measured in docs/methods.md, "Ties and the
#   support on FrozenLake").
extends: frozenlake
method: d2t2-steer-n
actor:
  q_margin: 0.01
  action_min_prob: 0.0
stages:
  guidance:
    params:
      head: codebook
