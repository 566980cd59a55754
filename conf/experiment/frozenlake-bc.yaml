extends: frozenlake
method: bc
