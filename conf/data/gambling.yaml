# A uniform behaviour policy over sure / gamble at every decision.
recipe: gambling
recipe_params:
  steps: 3
episodes: 2000
context_length: 3
batch_size: 64
