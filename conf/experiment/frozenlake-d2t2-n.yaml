extends: frozenlake
method: d2t2-n
