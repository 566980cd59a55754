# 1000 episodes from an epsilon-greedy (0.4) tabular Q-learning policy, as DoC's recipe.
recipe: frozenlake
recipe_params:
  p: 0.6
  map_name: 4x4
  epsilon: 0.4
episodes: 1000
context_length: 10
batch_size: 128
