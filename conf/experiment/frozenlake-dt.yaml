extends: frozenlake
method: dt
