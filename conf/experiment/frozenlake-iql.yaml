extends: frozenlake
method: iql
