extends: pointmaze
method: vdt
