extends: pointmaze
method: bc
