# IDM drivers with a random headway per episode and small action noise (SPLT's recipe).
recipe: tailgate
recipe_params:
  d_mark: 50.0
episodes: 2800
context_length: 5
batch_size: 128
