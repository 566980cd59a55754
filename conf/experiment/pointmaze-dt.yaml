extends: pointmaze
method: dt
