extends: pointmaze
method: iql
