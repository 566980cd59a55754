extends: frozenlake
method: vdt
