# A uniform behaviour policy over sure / gamble at every decision; each choice is visible in
# the next state (state: choice), its result paid one step later, so an episode is 4 steps.
recipe: gambling
recipe_params:
  steps: 3
  state: choice
episodes: 2000
context_length: 4
batch_size: 128
