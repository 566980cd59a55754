# A uniform behaviour policy over sure / gamble at every decision; each outcome is visible in
# the next state (reveal_outcome) and paid one step later, so an episode is 4 steps.
recipe: gambling
recipe_params:
  steps: 3
  reveal_outcome: true
episodes: 2000
context_length: 4
batch_size: 64
