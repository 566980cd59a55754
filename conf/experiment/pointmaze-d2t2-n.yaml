extends: pointmaze
method: d2t2-n
