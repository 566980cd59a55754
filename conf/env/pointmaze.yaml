# gymnasium-robotics PointMaze (needs `pip install -e ".[tasks]"`); dict observations.
# The env's defaults, as the recipe collects with: a continuing task (reward 1 per step within
# 0.45 of the goal, truncated at the time limit), so returns compare with the dataset's
# ref_min_score / ref_max_score and the normalised score means what D4RL's does.
id: PointMaze_UMaze-v3
