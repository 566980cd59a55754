extends: gambling
method: bc
