# Ours on FrozenLake (every dataset of the task: epsilon-greedy, `weak`, `mixture`), two actor
# settings over the defaults (docs/methods.md, "Ties and the support on FrozenLake"):
# - q_margin 0.01: the critic overrides the policy's own pick (the most probable code and the
#   greedy action under it) only when its choice is worth more than 0.01 success probability
#   more. The critic is undiscounted and time-aware: on the deterministic map (p = 1) every safe
#   action is worth the goal while time is left, so its argmax among them is a coin flip by noise,
#   and ours bumped into walls until time ran out on some seeds.
# - action_min_prob 0.05: the recipe's behaviours are epsilon-greedy (epsilon 0.4 by default), so
#   every action has probability >= 0.1 in the data; the default threshold 0.1 sat on that edge
#   and left it to the policy's estimate which in-support actions the critic may pick.
extends: frozenlake
method: d2t2-steer-n
stages:
  guidance:
    params:
      head: codebook
      q_margin: 0.01
      action_min_prob: 0.05
