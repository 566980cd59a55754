# Tailgate driving (paper section 4): the lead car brakes before the stop mark with prob. 0.5.
id: d2t2/Tailgate-v0
kwargs:
  d_mark: 50.0
