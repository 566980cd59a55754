# A noisy waypoint controller over a grid planner (the D4RL maze2d recipe), a new goal per episode.
recipe: pointmaze
recipe_params:
  maze: umaze
episodes: 200
context_length: 20
batch_size: 128
