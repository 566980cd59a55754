# gymnasium-robotics PointMaze (needs `pip install -e ".[tasks]"`); dict observations.
id: PointMaze_UMaze-v3
kwargs:
  continuing_task: false
